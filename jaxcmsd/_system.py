"""The system interface: any continuous-time plant ``dx/dt = f(t, x, u)``.

A system is an `eqx.Module` whose fields are its physical parameters (pytree leaves:
differentiable, and batched by giving them a leading axis) and whose `vector_field`
is the right-hand side. Everything that runs a true plant (`jaxcmsd.simulate_plant`,
`jaxcmsd.rollout_plant`, `jaxcmsd.Scenarios`, `jaxcmsd.sweep`, `jaxcmsd.tune_qr`)
takes any `AbstractSystem` and reads its dimensions from it; nothing dispatches on a
concrete system type (equinox's abstract/final pattern).
"""

import abc
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, DTypeLike, Float, Int, PyTree, Real

from ._custom_types import ScalarLike, all_finite, positive_finite
from ._linalg import expm


class AbstractSystem(eqx.Module):
    """A continuous-time plant ``dx/dt = f(t, x, u)``.

    A subclass's own fields are its physical parameters: pytree leaves, so they are
    differentiable, and batched by giving them a leading axis
    ([`jaxcmsd.sample_params`][]); [`jaxcmsd.get_param`][] and
    [`jaxcmsd.replace_params`][] address them by name. How to write one:
    [your own system](../guides/your-own-system.md) and
    [extending jaxcmsd](../guides/extending.md#a-new-system).

    **Fields** (abstract; a subclass gives them as Python ints: a class attribute, a
    static field or a property):

    - `n_states`: the size ``n`` of the state ``x``.
    - `n_inputs`: the size ``m`` of the input ``u``.

    **Subclasses define** `vector_field(t, x, u)`: ``dx/dt`` at time `t` (a
    scalar), state `x` `(n_states,)` and input `u` `(n_inputs,)`, returning shape
    `(n_states,)`. The rest has defaults:

    - `check()`: the system with run-time checks (`eqx.error_if`) on its parameters,
      attached to the returned values so that they survive `jit`; the default
      checks that every floating parameter is finite.
    - `state_names`, `input_names`: labels (default ``x0, x1, ...``, ``u0, ...``).
    - `linearise(x, u)`: ``(A, B)``, the Jacobians of `vector_field` at ``(x, u)``
      by `jax.jacfwd` (default: at the origin).
    - `discretise(dt, x, u)`: the exact zero-order-hold discretisation of that
      linearisation ([`jaxcmsd.zoh_discretise`][]).
    - `astype(dtype)`: the system with its floating parameters (and Python
      numbers) as arrays of `dtype`.
    - `on_interval(k, t0, dt)`: the system to integrate over sample interval `k`
      (default: itself), for a system with something that changes on sample
      instants.

    **Raises:** `TypeError` (equinox's) on instantiating a subclass that lacks
    `vector_field`, `n_states` or `n_inputs`.

    A new system in a few lines:

        class Duffing(jaxcmsd.AbstractSystem):
            k: float = 1.0
            mu: float = 0.5
            n_states = 2
            n_inputs = 1

            def vector_field(self, t, x, u):
                return jnp.stack([x[1], -self.k * x[0] - self.mu * x[0] ** 3 + u[0]])
    """

    n_states: eqx.AbstractVar[int]
    n_inputs: eqx.AbstractVar[int]

    @abc.abstractmethod
    def vector_field(
        self, t: ScalarLike, x: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n"]:
        """``dx/dt`` at time `t` (scalar), state `x` `(n_states,)` and input `u`
        `(n_inputs,)`; returns shape `(n_states,)`."""

    def check(self) -> "AbstractSystem":
        """`self` with a run-time check that every floating parameter is finite."""
        return jax.tree.map(
            lambda p: (
                eqx.error_if(
                    p,
                    ~jnp.all(jnp.isfinite(p)),
                    f"{type(self).__name__}: parameters must be finite",
                )
                if eqx.is_inexact_array(p)
                else p
            ),
            self,
        )

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(f"x{i}" for i in range(self.n_states))

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(f"u{i}" for i in range(self.n_inputs))

    def astype(self, dtype: DTypeLike) -> "AbstractSystem":
        """The same system with its floating parameters (and Python numbers) as
        arrays of `dtype`; integer and boolean arrays are kept."""

        def cast(p):
            if isinstance(p, bool):
                return p
            if isinstance(p, (int, float)) or eqx.is_inexact_array(p):
                return jnp.asarray(p, dtype)
            return p

        return jax.tree.map(cast, self)

    def linearise(
        self,
        x: Real[ArrayLike, " n"] | None = None,
        u: Real[ArrayLike, " m"] | None = None,
        t: ScalarLike = 0.0,
        dtype: DTypeLike | None = None,
    ) -> tuple[Float[Array, "n n"], Float[Array, "n m"]]:
        """``(A, B)``, the Jacobians of `vector_field` with respect to the state and
        the input at ``(t, x, u)`` (default: the origin), by `jax.jacfwd`.

        **Returns:** `A` `(n_states, n_states)`, `B` `(n_states, n_inputs)`, in the
        dtype of `x` and `u` (or `dtype`, default JAX's default float).
        """
        dtype = jnp.result_type(
            float, *(v for v in (x, u) if v is not None), *([dtype] if dtype else [])
        )
        x = jnp.zeros(self.n_states, dtype) if x is None else jnp.asarray(x, dtype)
        u = jnp.zeros(self.n_inputs, dtype) if u is None else jnp.asarray(u, dtype)
        sys = self.astype(dtype)
        try:
            # A Python time as an array: one compiled program for every `t`.
            return _compiled_jacobians(
                sys, jnp.asarray(t) if isinstance(t, (int, float)) else t, x, u
            )
        except (jax.errors.ConcretizationTypeError, ValueError):
            # A vector field that needs concrete values (Python control flow on a
            # parameter or on `t`), or a system with unhashable non-array fields:
            # differentiated eagerly (the same error, if any, is then raised there).
            return _jacobians(sys, t, x, u)

    def on_interval(
        self, k: Int[ArrayLike, ""], t0: ScalarLike, dt: ScalarLike
    ) -> "AbstractSystem":
        """The system integrated over sample interval `k` (an `int32` scalar), which
        starts at `t0` and lasts `dt`, of a sampled-data run: itself, by default. A
        system with something that changes on sample instants returns the system of
        that interval (itself with that interval's value fixed, or, for a
        `jaxcmsd.systems.Switched` of two systems of one kind, the one whose
        parameters hold there), so that no solver stage at an interval's ends sees
        the next one's (`jaxcmsd.systems.Switched`, `SampledDisturbance`)."""
        return self

    def discretise(
        self,
        dt: ScalarLike,
        x: Real[ArrayLike, " n"] | None = None,
        u: Real[ArrayLike, " m"] | None = None,
        dtype: DTypeLike | None = None,
    ) -> tuple[Float[Array, "n n"], Float[Array, "n m"]]:
        """``(Ad, Bd)``: the exact zero-order-hold discretisation, at sample time
        `dt`, of the linearisation at ``(x, u)`` (default: the origin)."""
        return zoh_discretise(*self.linearise(x, u, dtype=dtype), dt)


def _jacobians(system, t, x, u):
    return jax.jacfwd(lambda x, u: system.vector_field(t, x, u), argnums=(0, 1))(x, u)


# One compiled program per system structure and shapes: eagerly, `jacfwd` of the
# vector field was traced anew and ran op by op (a dozen small programs compiled on
# the first call of each system).
_compiled_jacobians = eqx.filter_jit(_jacobians)


class ODESystem(AbstractSystem):
    """A system from a plain function ``fn(t, x, u, params) -> dx/dt``: no subclass
    needed.

    **Fields:** `fn` (static); `n_states`, `n_inputs` (static ints); `params`, any
    pytree of arrays or Python floats (a dict ``{"k": 1.0, "c": 0.1}``, nested dicts or
    modules), whose entries `jaxcmsd.replace_params`, `jaxcmsd.get_param` and
    `jaxcmsd.sample_params` address as ``"params.k"``; array entries are
    differentiable and vmappable like any field (`jax.grad` through
    `replace_params`, or pass arrays to `eqx.filter_grad`: Python floats are static
    there); `names`: optional `(state_names, input_names)` (static).
    """

    fn: Callable[..., Any] = eqx.field(static=True)
    n_states: int = eqx.field(static=True)
    n_inputs: int = eqx.field(static=True)
    params: PyTree = None
    names: tuple[Sequence[str], Sequence[str]] | None = eqx.field(
        static=True, default=None
    )

    def __check_init__(self):
        for name in ("n_states", "n_inputs"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(
                    f"ODESystem: {name} must be a positive int, got {value!r}"
                )
        if not callable(self.fn):
            raise ValueError("ODESystem: fn must be callable as fn(t, x, u, params)")

    def vector_field(
        self, t: ScalarLike, x: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n"]:
        return self.fn(t, x, u, self.params)

    @property
    def state_names(self) -> tuple[str, ...]:
        return super().state_names if self.names is None else tuple(self.names[0])

    @property
    def input_names(self) -> tuple[str, ...]:
        return super().input_names if self.names is None else tuple(self.names[1])


def as_parameters(system):
    """`system` with its Python-float parameters as arrays (so that new values never
    trigger a recompile); integers, booleans and everything else are kept."""
    return jax.tree.map(lambda p: jnp.asarray(p) if isinstance(p, float) else p, system)


def batch_axes(system):
    """`vmap` axes of a per-scenario batch of `system`: 0 on every floating array
    parameter, `None` on anything else (integers, flags)."""
    return jax.tree.map(lambda p: 0 if eqx.is_inexact_array(p) else None, system)


def _path_get(obj, part: str):
    if isinstance(obj, Mapping):
        return obj[part]
    return getattr(obj, part)


def _resolve(system, name: str):
    """The node at dotted path `name` (attributes, or keys of mappings)."""
    node = system
    for part in name.split("."):
        try:
            node = _path_get(node, part)
        except (KeyError, AttributeError, TypeError):
            raise ValueError(
                f"{type(system).__name__} has no parameter {name!r}"
            ) from None
    return node


def get_param(system: AbstractSystem, name: str) -> PyTree:
    """The parameter of `system` at `name`: a field name (``"k1"``) or a dotted
    path into nested modules and mappings (``"params.k"`` for an `ODESystem`).

    **Arguments:**

    - `system`: any [`jaxcmsd.AbstractSystem`][] (or a batch of them, as
      [`jaxcmsd.sample_params`][] makes).
    - `name`: the parameter's name, its parts separated by ``.``: attributes of
      modules, keys of mappings.

    **Returns:** the value stored there, as it is (a Python float, an array of any
    shape, with the batch's leading axis for a batch, or a nested module or
    mapping when `name` stops above a leaf); nothing is copied or converted.

    **Raises:** `ValueError` naming the parameter if there is none.
    """
    return _resolve(system, name)


def replace_params(system: AbstractSystem, values: Mapping[str, Any]) -> AbstractSystem:
    """A copy of `system` with the parameters named in `values` replaced.

    **Arguments:** `system`; `values`, ``{name: value}`` with names as for
    `jaxcmsd.get_param` (``"k1"``, ``"params.k"``).

    **Returns:** the new system (differentiable in the new values).

    **Raises:** `ValueError` naming an unknown parameter.
    """
    for name, value in values.items():
        _resolve(system, name)  # the error names the parameter
        try:
            system = _set_path(system, name.split("."), value)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"{type(system).__name__}.{name} cannot be replaced: it is not a "
                f"parameter (a static field or a class attribute?): {e}"
            ) from None
    return system


def _set_path(node, parts, value):
    if not parts:
        return value
    head, rest = parts[0], parts[1:]
    if isinstance(node, Mapping):
        new = dict(node)
        new[head] = _set_path(node[head], rest, value)
        return new
    child = _set_path(getattr(node, head), rest, value)
    return eqx.tree_at(
        lambda n: getattr(n, head), node, child, is_leaf=lambda x: x is None
    )


def zoh_discretise(
    a: Real[ArrayLike, "n n"], b: Real[ArrayLike, "n m"], dt: ScalarLike
) -> tuple[Float[Array, "n n"], Float[Array, "n m"]]:
    """Exact zero-order-hold discretisation of ``dX/dt = A X + B U``.

    Uses the block matrix exponential ``expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]``
    (Van Loan), so that ``X_{k+1} = Ad X_k + Bd U_k`` holds exactly for inputs held
    constant over each sample interval. The exponential is plain JAX (no LAPACK), so
    `zoh_discretise` can be vmapped (e.g. over sampled plants) and differentiated.

    **Arguments:**

    - `a`: shape `(n, n)`; `b`: shape `(n, m)`; `dt`: sample time > 0 (finite).

    **Returns:** `(Ad, Bd)` of shapes `(n, n)` and `(n, m)`.

    **Raises:** `ValueError` if the shapes of `a` and `b` do not fit, or for a
    concrete `dt` that is not positive and finite (``dt = 0`` would give the
    identity, ``dt < 0`` backward time) or concrete `a`, `b` that are not finite;
    under `jit` the same checks by `eqx.error_if` on the returned matrices.
    """
    # The value checks first, on the arguments as given (see `checked`).
    dt = positive_finite(dt, "zoh_discretise: dt")
    a = all_finite(a, "zoh_discretise: a")
    b = all_finite(b, "zoh_discretise: b")
    if (
        a.ndim != 2
        or a.shape[0] != a.shape[1]
        or b.ndim != 2
        or b.shape[0] != a.shape[0]
        or a.shape[0] < 1
    ):
        raise ValueError(
            "zoh_discretise needs a of shape (n, n), n >= 1, and b of shape (n, m); "
            f"got a {a.shape} and b {b.shape}"
        )
    return _zoh(a, b, dt)


@eqx.filter_jit  # one compiled program per shape: eager calls are then cheap
def _zoh(a, b, dt):
    n, m = b.shape
    top = jnp.concatenate([a, b], axis=1)
    block = jnp.concatenate([top, jnp.zeros((m, n + m), top.dtype)], axis=0)
    e = expm(block * dt)
    return e[:n, :n], e[:n, n:]
