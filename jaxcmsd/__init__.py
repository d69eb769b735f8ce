"""jaxcmsd: identify and control nonlinear systems with Kronecker-power polynomial
models, in JAX. Its first system is the coupled mass-spring-damper (CMSD) of
"Nonlinear Identification and Control of Coupled Mass-Spring-Damper System using
Polynomial Structures" (equation numbers in the docstrings refer to that paper).
"""

from ._closed_loop import (
    BatchRollout as BatchRollout,
    PolynomialClosedLoop as PolynomialClosedLoop,
)
from ._controllers import (
    LinearController as LinearController,
    PolynomialController as PolynomialController,
)
from ._dare import solve_dare as solve_dare
from ._design import LQRDesign as LQRDesign
from ._diagnostics import (
    CollinearGroup as CollinearGroup,
    RegressorDiagnostics as RegressorDiagnostics,
    regressor_diagnostics as regressor_diagnostics,
)
from ._experiments import (
    PAPER_X0 as PAPER_X0,
    Dataset as Dataset,
    add_measurement_noise as add_measurement_noise,
    paper_experiment as paper_experiment,
    run_experiment as run_experiment,
)
from ._gains import (
    closed_loop_coefficients as closed_loop_coefficients,
    kronecker_gains as kronecker_gains,
)
from ._identify import (
    ModelFit as ModelFit,
    evaluate_model as evaluate_model,
    identify as identify,
)
from ._kron import (
    input_kron as input_kron,
    kron_gain_lift as kron_gain_lift,
    kron_power as kron_power,
    kron_to_unique as kron_to_unique,
    monomials as monomials,
    n_monomials as n_monomials,
    unique_monomials as unique_monomials,
    unique_to_kron as unique_to_kron,
)
from ._lqr import dlqr as dlqr, lqr_gain as lqr_gain
from ._metrics import mse as mse, vaf as vaf
from ._model import PolynomialModel as PolynomialModel
from ._objectives import (
    ClosedLoopObjective as ClosedLoopObjective,
    mean_over_runs as mean_over_runs,
    quadratic_cost as quadratic_cost,
    settling_cost as settling_cost,
)
from ._plant import (
    CMSDParams as CMSDParams,
    cmsd_vector_field as cmsd_vector_field,
    linearised_plant as linearised_plant,
    zoh_discretise as zoh_discretise,
)
from ._rls import (
    RecursiveLeastSquares as RecursiveLeastSquares,
    RLSResult as RLSResult,
    RLSState as RLSState,
    rls as rls,
)
from ._rollout import (
    Rollout as Rollout,
    rollout_model as rollout_model,
    rollout_plant as rollout_plant,
)
from ._saved import (
    SavedHeader as SavedHeader,
    load_dataset as load_dataset,
    load_gains as load_gains,
    load_model as load_model,
    read_header as read_header,
    save_dataset as save_dataset,
    save_gains as save_gains,
    save_model as save_model,
)
from ._scenarios import (
    Scenarios as Scenarios,
    initial_state_grid as initial_state_grid,
    sample_initial_states as sample_initial_states,
    sample_params as sample_params,
)
from ._signals import (
    multisine as multisine,
    multisine_frequencies as multisine_frequencies,
    paper_input as paper_input,
    prbs as prbs,
)
from ._simulate import simulate_plant as simulate_plant
from ._status import (
    ESCAPED as ESCAPED,
    NONFINITE as NONFINITE,
    NOT_CONVERGED as NOT_CONVERGED,
    SOLVER_FAILED as SOLVER_FAILED,
    SUCCESS as SUCCESS,
    status_name as status_name,
)
from ._structure import Structure as Structure
from ._sweep import (
    SweepResult as SweepResult,
    closed_loop_runs as closed_loop_runs,
    summarise as summarise,
    sweep as sweep,
)
from ._tuning import (
    TuningHistory as TuningHistory,
    TuningResult as TuningResult,
    tune_qr as tune_qr,
)
from ._weights import (
    CholeskyWeights as CholeskyWeights,
    DiagonalWeights as DiagonalWeights,
)

__version__ = "0.1.0"
