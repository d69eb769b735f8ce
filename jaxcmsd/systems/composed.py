"""Systems made from systems: a plant whose parameters change at a known time, and a
plant driven by an unmeasured disturbance (smooth, or held per sample as process
noise). Both are `AbstractSystem`s, so they
simulate, sweep and tune like any other (and vmap over their array fields: a batch of
disturbances is one `Disturbed` with a leading axis on its phases).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, DTypeLike, Float, Int, PRNGKeyArray, Real

from .._custom_types import ParamLike, ScalarLike, is_concrete, positive_finite
from .._system import AbstractSystem


class _Composed(AbstractSystem):
    """A system made from others: its sizes and names are those of `_base`."""

    @property
    def _base(self) -> AbstractSystem:
        raise NotImplementedError

    @property
    def n_states(self) -> int:
        return self._base.n_states

    @property
    def n_inputs(self) -> int:
        return self._base.n_inputs

    @property
    def state_names(self) -> tuple[str, ...]:
        return self._base.state_names

    @property
    def input_names(self) -> tuple[str, ...]:
        return self._base.input_names


class Switched(_Composed):
    """``before`` until ``t_switch``, ``after`` from then on: e.g. a mass that
    doubles or a spring that loses stiffness at t = 10 s.

    **Fields:** `before`, `after`, two systems with the same state and input sizes
    (typically one system with some parameters replaced, `jaxcmsd.replace_params`);
    `t_switch` (s). The switch is differentiable in every parameter of both: for two
    systems of one structure whose parameters have one shape and dtype (one system
    with parameters replaced) the parameters are selected and one vector field
    evaluated, otherwise both vector fields are evaluated and one is selected.

    **In a sampled-data loop** (`jaxcmsd.rollout_plant`, `simulate_plant`'s sampled
    form) each sample interval is one system's: `before`'s where the interval's
    midpoint is before `t_switch`, else `after`'s (`on_interval`). A switch on a
    sample instant is then exact, even for the solver stages at an interval's end
    (with one fixed step per sample the last stage of the interval before the
    switch is evaluated at ``t_switch`` itself); a switch inside an interval moves
    to the nearest sample instant. Integrated continuously (`simulate_plant` with a
    forcing function, `ts`), the switch is at `t_switch`.

    **Raises:** `ValueError` if the two systems' sizes differ.
    """

    before: AbstractSystem
    after: AbstractSystem
    t_switch: ParamLike

    def __check_init__(self):
        for name in ("before", "after"):
            if not isinstance(getattr(self, name), AbstractSystem):
                raise ValueError(f"Switched: {name} must be an AbstractSystem")
        sizes = [(s.n_states, s.n_inputs) for s in (self.before, self.after)]
        if sizes[0] != sizes[1]:
            raise ValueError(
                f"Switched: before and after must have the same (n_states, n_inputs); "
                f"got {sizes[0]} and {sizes[1]}"
            )

    @property
    def _base(self) -> AbstractSystem:
        return self.before

    def on_interval(
        self, k: Int[ArrayLike, ""], t0: ScalarLike, dt: ScalarLike
    ) -> AbstractSystem:
        before = self.before.on_interval(k, t0, dt)
        after = self.after.on_interval(k, t0, dt)
        early = t0 + 0.5 * dt < self.t_switch
        # Two systems of one kind: the interval's own, its parameters selected once
        # per interval (see `vector_field`).
        one = _select(early, before, after)
        if one is not None:
            return one
        # Otherwise the interval's system as a switch at -inf or +inf (a pytree of
        # the same structure, so vmap and grad see one program).
        inf = jnp.asarray(jnp.inf, jnp.result_type(t0, float))
        return Switched(before, after, jnp.where(early, inf, -inf))

    def check(self) -> "Switched":
        """The switch with the checks of both systems (their `check()`)."""
        return Switched(self.before.check(), self.after.check(), self.t_switch)

    def vector_field(
        self, t: ScalarLike, x: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n"]:
        early = jnp.asarray(t) < self.t_switch
        # Two systems of one kind that differ only in array values (one system with
        # parameters replaced, the usual case): the parameters are selected and the
        # vector field evaluated once, half the work (the selection is one per
        # interval of the sampled loops). The same values
        # and the same derivatives as selecting between the two vector fields,
        # which is what systems of different kinds get.
        one = _select(early, self.before, self.after)
        if one is not None:
            return one.vector_field(t, x, u)
        return jnp.where(
            early, self.before.vector_field(t, x, u), self.after.vector_field(t, x, u)
        )


def _selectable(b, a) -> bool:
    """Whether leaves `b` and `a` are floating values of one shape and one dtype (a
    Python float takes the other's), so that one can stand for the other."""
    floating = [
        eqx.is_array_like(x) and jnp.issubdtype(jnp.result_type(x), jnp.inexact)
        for x in (b, a)
    ]
    if not all(floating) or jnp.shape(b) != jnp.shape(a):
        return False
    weak = isinstance(b, float) or isinstance(a, float)
    return weak or jnp.result_type(b) == jnp.result_type(a)


def _same(b, a) -> bool:
    """Whether two leaves that are not selected are one and the same: the same
    object, or equal Python scalars or strings."""
    if b is a:
        return True
    plain = (bool, int, float, complex, str)
    return isinstance(b, plain) and type(b) is type(a) and b == a


def _select(early, before, after):
    """`before`'s parameters where `early`, else `after`'s, in one system of their
    common structure. `None` (the caller then evaluates both systems) unless the two
    have one structure whose leaves are floating values of one shape and dtype or
    the same in both (a selection must not broadcast: two disturbances of different
    lengths are two systems)."""
    leaves_b, tree_b = jax.tree.flatten(before)
    leaves_a, tree_a = jax.tree.flatten(after)
    if tree_b != tree_a:
        return None
    leaves = []
    for b, a in zip(leaves_b, leaves_a):
        if _same(b, a):
            leaves.append(b)
        elif _selectable(b, a):
            leaves.append(jnp.where(early, b, a))
        else:
            return None
    return jax.tree.unflatten(tree_b, leaves)


class SinusoidalDisturbance(eqx.Module):
    """``d_i(t) = sum_j a_ij sin(2 pi f_j t + phi_ij)``: a smooth force disturbance
    with one column of amplitudes and phases per frequency.

    **Fields:** `amplitudes` `(m, F)`, `frequencies` `(F,)` in Hz, `phases` `(m, F)`
    in rad.

    Build a random one with `SinusoidalDisturbance.random(key, m, ...)`.
    """

    amplitudes: Real[ArrayLike, "*#batch m F"]
    frequencies: Real[ArrayLike, "*#batch F"]
    phases: Real[ArrayLike, "*#batch m F"]

    @classmethod
    def random(
        cls,
        key: PRNGKeyArray,
        n_inputs: int,
        *,
        rms: ScalarLike | Real[ArrayLike, " m"] = 0.1,
        f_max: ScalarLike = 1.0,
        n_tones: int = 8,
        dtype: DTypeLike | None = None,
    ) -> "SinusoidalDisturbance":
        """`n_tones` tones on ``(0, f_max]`` (equally spaced), random phases, each
        input of root-mean-square `rms` (a scalar or `(n_inputs,)`)."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        freqs = f_max * jnp.arange(1, n_tones + 1, dtype=dtype) / n_tones
        phases = jax.random.uniform(key, (n_inputs, n_tones), dtype, 0.0, 2 * jnp.pi)
        rms = jnp.broadcast_to(jnp.asarray(rms, dtype), (n_inputs,))
        amps = jnp.broadcast_to((rms * jnp.sqrt(2.0 / n_tones))[:, None],
                                (n_inputs, n_tones))  # fmt: skip
        return cls(amps, freqs, phases)

    def __call__(self, t):
        """The disturbance ``d(t)``, shape `(n_inputs,)`."""
        arg = 2 * jnp.pi * self.frequencies * t + self.phases
        return jnp.sum(self.amplitudes * jnp.sin(arg), axis=-1)


class SampledDisturbance(eqx.Module):
    """A disturbance held over each sample interval, like the input: ``d(t) = w_k``
    on ``[k dt, (k+1) dt)``, zero after the last sample. It is the discrete process
    noise of the Kalman filter's model, ``x_{k+1} = A x_k + B (u_k + w_k)`` for a ZOH
    discretisation ``(A, B)``: white when the ``w_k`` are.

    **Fields:** `values` `(N, m)`; `dt` the sample time.

    In a sampled-data loop (`jaxcmsd.rollout_plant`, `simulate_plant`'s sampled form)
    interval ``k`` is integrated with ``w_k`` fixed (`on_interval`), so the samples'
    boundaries are exact; a loop whose sample time is not `dt` would read other
    samples than the times say, and is refused (`eqx.error_if` on the value, "its
    sample time"). Evaluated at a time ``t`` (the continuous form) it gives
    ``w_floor(t / dt)``.

    `SampledDisturbance.white(key, n_samples, n_inputs, std, dt)` draws Gaussian
    samples.
    """

    values: Float[Array, "*batch N m"] = eqx.field(converter=jnp.asarray)  # NumPy too
    dt: ScalarLike

    def __check_init__(self):
        # A concrete sample time is checked now (a traced one by `on_interval`).
        if is_concrete(self.dt):
            positive_finite(self.dt, "SampledDisturbance: dt")

    @classmethod
    def white(
        cls,
        key: PRNGKeyArray,
        n_samples: int,
        n_inputs: int,
        std: ScalarLike | Real[ArrayLike, " m"],
        dt: ScalarLike,
        dtype: DTypeLike | None = None,
    ) -> "SampledDisturbance":
        """Independent ``N(0, std^2)`` samples (`std` a scalar or `(n_inputs,)`)."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        w = jax.random.normal(key, (n_samples, n_inputs), dtype)
        return cls(w * jnp.asarray(std, dtype), dt)

    def held(self, k: Int[ArrayLike, ""]) -> Float[Array, " m"]:
        """``w_k`` (zero past the last sample)."""
        n = self.values.shape[-2]
        inside = (k >= 0) & (k < n)
        return jnp.where(inside, self.values[jnp.clip(k, 0, n - 1)], 0)

    def __call__(self, t):
        """The disturbance at time `t`: ``w_k`` for ``k = floor(t / dt)``."""
        return self.held(jnp.floor(jnp.asarray(t) / self.dt).astype(jnp.int32))

    def on_interval(
        self, k: Int[ArrayLike, ""], t0: ScalarLike, dt: ScalarLike
    ) -> "_Held":
        """The disturbance of interval `k`: ``w_k``, constant."""
        dt = jnp.asarray(dt)
        own = jnp.asarray(self.dt, dt.dtype)
        value = eqx.error_if(
            self.held(k),
            jnp.abs(own - dt) > 1e-5 * jnp.abs(dt),
            "SampledDisturbance: its dt is not the loop's sample time",
        )
        return _Held(value)


class _Held(eqx.Module):
    value: Float[Array, " m"]

    def __call__(self, t):
        return self.value


class Disturbed(_Composed):
    """`system` with an unmeasured disturbance added to its input:
    ``dx/dt = f(t, x, u + d(t))``.

    **Fields:** `system`; `disturbance`, a callable ``t -> (n_inputs,)`` that is a
    pytree (`SinusoidalDisturbance`, `SampledDisturbance`: their arrays vmap and
    differentiate); one that changes on sample instants also defines
    `on_interval(k, t0, dt)`, returning the disturbance of interval `k`.

    **Raises:** `ValueError` if the disturbance does not return `(n_inputs,)`.
    """

    system: AbstractSystem
    disturbance: eqx.Module

    def __check_init__(self):
        if not isinstance(self.system, AbstractSystem):
            raise ValueError("Disturbed: system must be an AbstractSystem")
        m = self.system.n_inputs
        try:
            shape = jax.eval_shape(self.disturbance, 0.0).shape
        except Exception as e:
            raise ValueError(f"Disturbed: disturbance(t) cannot be evaluated: {e}")
        # A batch of disturbances (leading axes) is allowed: vmap strips them.
        if shape[-1:] != (m,):
            raise ValueError(
                f"Disturbed: disturbance(t) must return shape ({m},), got {shape}"
            )

    @property
    def _base(self) -> AbstractSystem:
        return self.system

    def on_interval(
        self, k: Int[ArrayLike, ""], t0: ScalarLike, dt: ScalarLike
    ) -> "Disturbed":
        # A disturbance that changes on sample instants fixes its interval's value
        # (an `on_interval` of its own, as `SampledDisturbance`); others are
        # functions of time.
        d = self.disturbance
        held = getattr(d, "on_interval", None)
        return Disturbed(
            self.system.on_interval(k, t0, dt), d if held is None else held(k, t0, dt)
        )

    def check(self) -> "Disturbed":
        """The disturbed system with its system's checks (`check()`)."""
        return Disturbed(self.system.check(), self.disturbance)

    def vector_field(
        self, t: ScalarLike, x: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n"]:
        d = jnp.asarray(self.disturbance(t), x.dtype)
        return self.system.vector_field(t, x, u + d)
