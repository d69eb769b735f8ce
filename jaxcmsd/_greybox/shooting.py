"""How a gray-box fit simulates the record: `SingleShooting` (the whole record
from the initial state) or `MultipleShooting` (segments, each from its own fitted
state, joined by a continuity penalty), and the segments' simulation with its
structured Jacobian (`_shoot`)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from .._custom_types import ScalarLike, is_concrete
from .._simulate import Integrator
from .._system import AbstractSystem
from .parametrisation import _Transform, _with_values
from .problem import _Problem


class SingleShooting(eqx.Module):
    """Simulate the whole record from the initial state (the default of
    [`jaxcmsd.fit_parameters`][]): the simulation error over the record, its
    Jacobian by forward mode through the integrator.

    A record that a poor initial guess makes escape early cannot be fitted this
    way: use [`jaxcmsd.MultipleShooting`][].

    ```python
    import jaxcmsd as jc

    shooting = jc.SingleShooting()  # what fit_parameters(shooting=None) uses
    # jc.fit_parameters(guess, data, free=("k1",), shooting=shooting)
    ```
    """


def _python(value):
    """A NumPy integer or bool as the Python one (a static field must hash as a
    Python value); anything else as it is, for the checks to name."""
    if isinstance(value, np.integer | np.bool_):
        return value.item()
    return value


class MultipleShooting(eqx.Module):
    """Cut the record into segments of `segment_length` sample intervals, each
    simulated from its own initial state, which is fitted too; continuity between
    segments is a quadratic penalty. A segment that escapes cannot spoil the
    others, which is what makes long or sensitive records (softening springs,
    chaotic responses) fit from poor guesses. See [gray-box
    fitting](../guides/greybox.md#multiple-shooting).

    ```python
    import jaxcmsd as jc

    shooting = jc.MultipleShooting(100, continuity=100.0, polish=True)
    # fit = jc.fit_parameters(guess, data, free=("k1", "k2"), shooting=shooting)
    # fit.method: "multiple shooting, then single shooting"
    ```

    **Fields:**

    - `segment_length`: sample intervals per segment, an int ``>= 1``; one at
      least as long as the record is single shooting.
    - `continuity`: the penalty's weight, positive and finite: the residual
      ``sqrt(continuity) (x_end_j - s_{j+1}) / scale`` per segment boundary, with
      ``scale`` the range of each state over the initial simulation and the data,
      so that a defect of the size of a state's range weighs like `continuity`
      samples of typical output error.
    - `polish`: refine the shooting solution by single shooting over the whole
      record (the penalty leaves it slightly off the least-squares one on noisy
      data); if that run fails (a chaotic record) the shooting solution is kept and
      `ParameterFit.polished` is false.

    **Raises:** `ValueError` for a `segment_length` that is not an int ``>= 1``, a
    `continuity` that is not positive and finite, or a `polish` that is not a
    bool.
    """

    segment_length: int | np.integer = eqx.field(static=True, converter=_python)
    continuity: ScalarLike = 100.0
    polish: bool | np.bool_ = eqx.field(default=True, static=True, converter=_python)

    def __check_init__(self):
        length = self.segment_length
        if isinstance(length, bool) or not isinstance(length, int | np.integer):
            raise ValueError(
                f"MultipleShooting: segment_length must be an int, got {length!r}"
            )
        if length < 1:
            raise ValueError(
                f"MultipleShooting: segment_length must be >= 1, got {length}"
            )
        if is_concrete(self.continuity):
            c = np.asarray(self.continuity)
            if c.shape != () or not np.isfinite(c) or not c > 0:
                raise ValueError(
                    "MultipleShooting: continuity must be positive and finite, got "
                    f"{self.continuity}"
                )
        if not isinstance(self.polish, bool | np.bool_):
            raise ValueError(
                f"MultipleShooting: polish must be a bool, got {self.polish!r}"
            )


def _segments(n_times: int, length: int | None):
    """Shooting segments: starts `(S,)`, and per segment the samples it is scored
    on (a mask `(S, L + 1)`) and the local index of the next segment's start."""
    last = n_times - 1
    if length is None or length >= last:
        return np.array([0]), np.ones((1, last + 1), bool), np.array([last]), last
    starts = list(range(0, last - length + 1, length))
    if starts[-1] + length < last:
        starts.append(last - length)  # equal lengths: the last one overlaps
    starts = np.asarray(starts)
    nominal = np.minimum(np.arange(len(starts)) * length, last)
    ends = np.append(nominal[1:], last + 1)
    local = np.arange(length + 1)
    glob = starts[:, None] + local[None, :]
    mask = (glob >= nominal[:, None]) & (glob < ends[:, None])
    nxt = np.append(nominal[1:] - starts[:-1], length)
    return starts, mask, nxt, length


class _ShootingContext(eqx.Module):
    """What every shooting segment needs (arrays: passed to `_shoot` as an
    argument, never closed over, so that its custom JVP sees them)."""

    system: AbstractSystem
    problem: _Problem
    transform: _Transform
    starts: Int[Array, " S"]
    nxt: Int[Array, " S"]
    integrator: Integrator


def _segment(z_p, s_j, start, nxt_j, ctx: _ShootingContext, static):
    """One segment: its outputs `(L+1, ny)` and its state at the next segment's
    start `(n,)`."""
    free, shapes, length = static
    sys = _with_values(ctx.system, free, shapes, ctx.transform(z_p))
    xs, _ = ctx.problem.simulate(sys, s_j, start, length, ctx.integrator)
    return ctx.problem.outputs(sys, xs), xs[nxt_j]


def _shoot_primal(z_p, s, ctx, static):
    def one(s_j, start, nxt_j):
        return _segment(z_p, s_j, start, nxt_j, ctx, static)

    return jax.vmap(one)(s, ctx.starts, ctx.nxt)


@eqx.filter_custom_jvp
def _shoot(z_p, s, ctx, *, static):
    """Every segment's outputs and end state. Its JVP uses the structure: segment
    ``j`` depends on the parameters and its own start ``s_j`` only, so the
    per-segment Jacobians (``q + n`` forward directions each, all segments in one
    `vmap`) give the Jacobian of the whole shooting residual at the cost of
    ``q + n`` simulations of the record, not ``q + n S``."""
    return _shoot_primal(z_p, s, ctx, static)


@_shoot.def_jvp
def _shoot_jvp(primals, tangents, *, static):
    z_p, s, ctx = primals
    t_p, t_s, _ = tangents
    out = _shoot_primal(z_p, s, ctx, static)

    def one(s_j, start, nxt_j):
        return jax.jacfwd(
            lambda zp, sj: _segment(zp, sj, start, nxt_j, ctx, static), argnums=(0, 1)
        )(z_p, s_j)

    # For each output (outputs, end state): its Jacobians (d/dz_p, d/ds_j).
    jac_ys, jac_end = jax.vmap(one)(s, ctx.starts, ctx.nxt)
    t_p = jnp.zeros_like(z_p) if t_p is None else t_p
    t_s = jnp.zeros_like(s) if t_s is None else t_s

    def apply(jac):
        d_p, d_s = jac
        return jnp.einsum("s...q,q->s...", d_p, t_p) + jnp.einsum(
            "s...n,sn->s...", d_s, t_s
        )

    return out, (apply(jac_ys), apply(jac_end))
