"""jaxcmsd: identify and control nonlinear systems with Kronecker-power polynomial
models, in JAX.

Any plant is an `AbstractSystem` (shipped: `jaxcmsd.systems`); the library layers
are the core (statuses, types, linear algebra), systems and their simulation, data
and identification, control design, closed loops (rollouts, sweeps, tuning), and
files and figures (`jaxcmsd.io`, `jaxcmsd.plot`). The reproduction of the paper that
started it, "Nonlinear Identification and Control of Coupled Mass-Spring-Damper
System using Polynomial Structures" (equation numbers in the docstrings refer to
it), is an application on top: `jaxcmsd.paper`, with the command line `jaxcmsd.cli`.
"""

from ._adaptive import (
    AdaptiveLQR as AdaptiveLQR,
    AdaptiveState as AdaptiveState,
    newton_dare as newton_dare,
)
from ._cache import (
    cache_programs_with_callbacks as cache_programs_with_callbacks,
    compilation_cache_callbacks as compilation_cache_callbacks,
    compilation_cache_dir as compilation_cache_dir,
    enable_compilation_cache as enable_compilation_cache,
    faster_cpu_compiles as faster_cpu_compiles,
)
from ._closed_loop import (
    BatchRollout as BatchRollout,
    PolynomialClosedLoop as PolynomialClosedLoop,
)
from ._controllers import (
    AbstractDynamicController as AbstractDynamicController,
    LinearController as LinearController,
    PolynomialController as PolynomialController,
)
from ._dare import solve_dare as solve_dare
from ._data import (
    Dataset as Dataset,
    IODataset as IODataset,
    add_measurement_noise as add_measurement_noise,
    run_experiment as run_experiment,
)
from ._design import LQRDesign as LQRDesign
from ._diagnostics import (
    CollinearGroup as CollinearGroup,
    RegressorDiagnostics as RegressorDiagnostics,
    regressor_diagnostics as regressor_diagnostics,
)
from ._estimation import (
    care as care,
    ctrb as ctrb,
    dlqe as dlqe,
    is_controllable as is_controllable,
    is_observable as is_observable,
    lqr as lqr,
    obsv as obsv,
)
from ._filters import (
    KalmanResult as KalmanResult,
    extended_kalman_filter as extended_kalman_filter,
    kalman_filter as kalman_filter,
)
from ._gains import (
    closed_loop_coefficients as closed_loop_coefficients,
    kronecker_gains as kronecker_gains,
)
from ._greybox import (
    Identifiability as Identifiability,
    MultipleShooting as MultipleShooting,
    ParameterFit as ParameterFit,
    SingleShooting as SingleShooting,
    fit_parameters as fit_parameters,
    parameter_identifiability as parameter_identifiability,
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
from ._loaders import load_io_data as load_io_data
from ._lqr import dlqr as dlqr, lqr_gain as lqr_gain
from ._metrics import (
    fit_percent as fit_percent,
    mse as mse,
    nrmse as nrmse,
    r2 as r2,
    rmse as rmse,
    vaf as vaf,
)
from ._model import PolynomialModel as PolynomialModel
from ._narx import (
    FitMetrics as FitMetrics,
    FROLSResult as FROLSResult,
    NARXFit as NARXFit,
    NARXModel as NARXModel,
    NARXStructure as NARXStructure,
    RefineResult as RefineResult,
    evaluate_narx as evaluate_narx,
    fit_narx as fit_narx,
    frols as frols,
    refine_free_run as refine_free_run,
    stlsq as stlsq,
)
from ._objectives import (
    ClosedLoopObjective as ClosedLoopObjective,
    mean_over_runs as mean_over_runs,
    quadratic_cost as quadratic_cost,
    settling_cost as settling_cost,
)
from ._observers import (
    KalmanObserver as KalmanObserver,
    LinearSensor as LinearSensor,
    OutputFeedback as OutputFeedback,
    ScheduledController as ScheduledController,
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
from ._simulate import (
    Integrator as Integrator,
    simulate_plant as simulate_plant,
)
from ._status import (
    DESIGN_FAILED as DESIGN_FAILED,
    ESCAPE_RADIUS as ESCAPE_RADIUS,
    ESCAPED as ESCAPED,
    NONFINITE as NONFINITE,
    NOT_CONVERGED as NOT_CONVERGED,
    RESULTS as RESULTS,
    SOLVER_FAILED as SOLVER_FAILED,
    SUCCESS as SUCCESS,
    run_failed as run_failed,
    status_name as status_name,
)
from ._stream import (
    StreamSummary as StreamSummary,
    load_runs as load_runs,
    stream_sweep as stream_sweep,
)
from ._structure import Structure as Structure
from ._subspace import (
    LinearStateSpace as LinearStateSpace,
    n4sid as n4sid,
)
from ._sweep import (
    RegionOfAttraction as RegionOfAttraction,
    SweepResult as SweepResult,
    closed_loop_runs as closed_loop_runs,
    region_of_attraction as region_of_attraction,
    summarise as summarise,
    sweep as sweep,
)
from ._system import (
    AbstractSystem as AbstractSystem,
    ODESystem as ODESystem,
    get_param as get_param,
    replace_params as replace_params,
    zoh_discretise as zoh_discretise,
)
from ._tuning import (
    TuningHistory as TuningHistory,
    TuningResult as TuningResult,
    evaluate_controller as evaluate_controller,
    tune_qr as tune_qr,
)
from ._version import __version__ as __version__
from ._weights import (
    CholeskyWeights as CholeskyWeights,
    DiagonalWeights as DiagonalWeights,
)
from .systems import (
    CMSDParams as CMSDParams,
    cmsd_vector_field as cmsd_vector_field,
    linearised_plant as linearised_plant,
)

# Names of the paper's reproduction that lived here before it became the application
# `jaxcmsd.paper`: still importable from `jaxcmsd`, loaded on first use so that the
# library never imports its applications.
_PAPER_NAMES = ("PAPER_X0", "paper_experiment")


def __getattr__(name):
    if name in _PAPER_NAMES:
        import importlib

        return getattr(importlib.import_module("jaxcmsd.paper"), name)
    raise AttributeError(f"module 'jaxcmsd' has no attribute {name!r}")
