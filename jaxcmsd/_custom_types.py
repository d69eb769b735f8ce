"""Shape aliases used across jaxcmsd (one place, as in diffrax's ``_custom_types``).

Dimension names: ``n`` state dimension (4 for the CMSD), ``m`` input dimension (2),
``N`` number of samples, ``T`` number of output times, ``*batch`` leading batch axes.
"""

from jaxtyping import Array, ArrayLike, Bool, Float, Int

Scalar = Float[Array, ""]
ScalarLike = Float[ArrayLike, ""]
IntScalar = Int[Array, ""]
BoolScalar = Bool[Array, ""]

State = Float[Array, "4"]
StateLike = Float[ArrayLike, "4"]
Input = Float[Array, "2"]
Inputs = Float[Array, "N 2"]
InputsLike = Float[ArrayLike, "N 2"]
Trajectory = Float[Array, "N+1 4"]
SampledStates = Float[Array, "T 4"]
Times = Float[Array, "T"]
