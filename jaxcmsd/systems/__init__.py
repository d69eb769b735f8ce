"""Systems shipped with jaxcmsd, each an [`jaxcmsd.AbstractSystem`][]:

- `CMSDParams`: the paper's coupled mass-spring-damper (eq. (21)), two masses, cubic
  springs, a force on each mass;
- `Duffing`: one mass with linear and cubic stiffness, damping and a force input;
- `Pendulum`: a damped pendulum with a torque input (not polynomial);
- `MassSpringChain`: N masses in a line with linear and cubic springs, forces on all
  or some of the masses (equal to `CMSDParams` for N = 2 with its parameters);
- `Switched`, `Disturbed` (with `SinusoidalDisturbance`): a system whose parameters
  change at a given time, and a system driven by an unmeasured input disturbance.
"""

from .chain import MassSpringChain as MassSpringChain
from .cmsd import (
    CMSDParams as CMSDParams,
    cmsd_vector_field as cmsd_vector_field,
    linearised_plant as linearised_plant,
)
from .composed import (
    Disturbed as Disturbed,
    SampledDisturbance as SampledDisturbance,
    SinusoidalDisturbance as SinusoidalDisturbance,
    Switched as Switched,
)
from .duffing import Duffing as Duffing
from .pendulum import Pendulum as Pendulum
