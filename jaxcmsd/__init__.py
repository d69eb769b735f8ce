"""jaxcmsd: identify and control nonlinear systems with Kronecker-power polynomial
models, in JAX. Its first system is the coupled mass-spring-damper (CMSD) of
"Nonlinear Identification and Control of Coupled Mass-Spring-Damper System using
Polynomial Structures" (equation numbers in the docstrings refer to that paper).
"""

from ._experiments import (
    Dataset as Dataset,
    add_measurement_noise as add_measurement_noise,
    paper_experiment as paper_experiment,
    run_experiment as run_experiment,
)
from ._plant import (
    CMSDParams as CMSDParams,
    cmsd_vector_field as cmsd_vector_field,
    linearised_plant as linearised_plant,
    zoh_discretise as zoh_discretise,
)
from ._signals import (
    multisine as multisine,
    paper_input as paper_input,
    prbs as prbs,
)
from ._simulate import simulate_plant as simulate_plant
from ._status import (
    ESCAPED as ESCAPED,
    NONFINITE as NONFINITE,
    SOLVER_FAILED as SOLVER_FAILED,
    SUCCESS as SUCCESS,
    status_name as status_name,
)

__version__ = "0.1.0"
