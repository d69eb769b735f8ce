"""Run statuses: one enumeration for every simulation, rollout, sweep and design.

A run never reports failure by returning ``inf``/``NaN``: it returns an integer status
alongside finite (held) states, so that a vmapped sweep can flag the members that failed
and carry on with the others (the pattern of diffrax's ``RESULTS``).

The table is `RESULTS`, an `eqx.Enumeration`; the integer codes (`SUCCESS`,
`ESCAPED`, ...) are its indices, which is what the status arrays returned by jaxcmsd
hold (plain `int32` arrays, so that they can be saved, compared with NumPy and
summed over a sweep). `held_step` is the one implementation of "stop a run at its
first failure and hold its state".
"""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree, Real, Shaped

from ._custom_types import IntScalar, ScalarLike
from ._linalg import max_abs

#: The escape radius of every run (true plant and identified model) unless told
#: otherwise: a run with ``max_i |x_i| > ESCAPE_RADIUS`` has escaped.
ESCAPE_RADIUS = 1e3


class RESULTS(eqx.Enumeration):
    """What happened to a run, as an `eqx.Enumeration`: one item per status
    (`RESULTS.success`, `RESULTS.escaped`, `RESULTS.solver_failed`,
    `RESULTS.nonfinite`, `RESULTS.not_converged`, `RESULTS.design_failed`), whose
    index is the status code (`SUCCESS`, `ESCAPED`, ...) and whose message is what
    a raising call says.

    The status arrays jaxcmsd returns hold the plain `int32` codes, not items:
    compare them with the constants (``run.status == jaxcmsd.SUCCESS``), name
    them with [`jaxcmsd.status_name`][], and test for failure with
    [`jaxcmsd.run_failed`][]. ``RESULTS[item]`` is an item's message. What each
    status means and what to do about it: [bad input and
    statuses](../guides/bad-input.md#statuses).

    **Fields** (the items, in code order):

    - `success` (code 0, `SUCCESS`): the run finished normally; no message.
    - `escaped` (1, `ESCAPED`): the state left the escape box.
    - `solver_failed` (2, `SOLVER_FAILED`): the ODE solver failed.
    - `nonfinite` (3, `NONFINITE`): the state or the input became non-finite.
    - `not_converged` (4, `NOT_CONVERGED`): a closed loop stayed bounded and
      finite but did not settle within its tolerance.
    - `design_failed` (5, `DESIGN_FAILED`): the controller's design failed; the
      run was not made.
    """

    success = ""
    escaped = (
        "the state diverged: it left the escape box (max |x_i| > escape_radius); pass "
        "return_status=True to get a status instead of an error"
    )
    solver_failed = (
        "the ODE solver failed (max_steps reached); raise max_steps or loosen "
        "rtol/atol, or pass return_status=True"
    )
    nonfinite = "the state or the input became non-finite; pass return_status=True"
    not_converged = (
        "the closed loop stayed bounded and finite but did not settle within tol"
    )
    design_failed = (
        "the controller's design failed (the DARE had no stabilising solution or a "
        "weight was not finite): its gains are placeholders"
    )


def _code(item) -> int:
    return int(item._value)


#: The run finished normally.
SUCCESS = _code(RESULTS.success)
#: A state left the escape box ``max |x_i| <= escape_radius`` (e.g. the softening
#: springs of the CMSD lose their restoring force and the masses run away).
ESCAPED = _code(RESULTS.escaped)
#: The ODE solver failed (maximum number of steps reached or step size underflow).
SOLVER_FAILED = _code(RESULTS.solver_failed)
#: A non-finite value appeared in the state or the input.
NONFINITE = _code(RESULTS.nonfinite)
#: Closed loops only: the run stayed bounded and finite but its final state is not
#: within the convergence tolerance (not stabilised in the horizon). A closed loop
#: that does converge reports `SUCCESS`; one that diverges reports `ESCAPED`.
NOT_CONVERGED = _code(RESULTS.not_converged)
#: Closed loops only: the controller came from a design that failed (e.g. a
#: `jaxcmsd.LQRDesign` whose DARE had no stabilising solution); the run was not made.
DESIGN_FAILED = _code(RESULTS.design_failed)

_NAMES = {
    SUCCESS: "success",
    ESCAPED: "escaped",
    SOLVER_FAILED: "solver_failed",
    NONFINITE: "nonfinite",
    NOT_CONVERGED: "not_converged",
    DESIGN_FAILED: "design_failed",
}


def status_name(code: Int[ArrayLike, "*shape"]) -> str | Shaped[np.ndarray, "*shape"]:
    """The name of a status code, or an array of names for an array of codes.

    **Arguments:**

    - `code`: an integer status (Python int or array of any shape) as returned by
      [`jaxcmsd.simulate_plant`][] with `return_status=True`.

    **Returns:** `"success"`, `"escaped"`, `"solver_failed"`, `"nonfinite"`,
    `"not_converged"` or `"design_failed"` (a NumPy array of such strings for array
    input).

    **Raises:** `ValueError` for a code that is not one of the above.
    """
    arr = np.asarray(code)
    unknown = set(np.unique(arr).tolist()) - set(_NAMES)
    if unknown:
        raise ValueError(f"unknown status code(s) {sorted(unknown)}")
    if arr.ndim == 0:
        return _NAMES[int(arr)]
    return np.vectorize(_NAMES.__getitem__, otypes=[object])(arr)


def run_failed(status: Int[ArrayLike, "*shape"]) -> Bool[ArrayLike, "*shape"]:
    """Whether a run failed: escaped, solver failed, non-finite or design failed (a
    run that is merely not converged did not fail). Works on NumPy and JAX arrays.

    **Arguments:**

    - `status`: status codes, an integer NumPy or JAX array of any shape (e.g. a
      sweep's `status` `(B,)`) or a Python int. A list is not an array: convert it
      with `np.asarray` first.

    **Returns:** a boolean array of the shape of `status` (NumPy for NumPy input,
    JAX for JAX input, traceable under `jit` and `vmap`), or a Python bool for an
    int. Unknown codes count as not failed.
    """
    return (
        (status == ESCAPED)
        | (status == SOLVER_FAILED)
        | (status == NONFINITE)
        | (status == DESIGN_FAILED)
    )


def raise_on_failure(x: PyTree, code: Int[ArrayLike, ""], where: str) -> PyTree:
    """`x` with a run-time error (`eqx.error_if`) if `code` is not `SUCCESS`, whose
    message names `where` and the status."""
    messages = [f"{where}: {m}" if m else "" for m in RESULTS._index_to_message]
    return eqx.branched_error_if(x, code != SUCCESS, code, messages)


def held_step(
    step: Callable[..., tuple[Float[Array, "*n"], Int[Array, ""]]],
    x: Real[ArrayLike, "*n"],
    u: Real[ArrayLike, "*m"],
    code: Int[ArrayLike, ""],
) -> tuple[Float[Array, "*n"], Float[Array, "*m"], IntScalar]:
    """One step of a run that stops at its first failure.

    A non-finite input fails the run before `step` sees it. A run that has failed
    steps the zero state with a zero input (cheap, and under `vmap` it does not hold
    the batch's solver loop hostage) and keeps its last good state and its status.

    **Arguments:** `step(x, u) -> (y, new_code)`; `x` the state; `u` the input
    proposed for this step; `code` the run's status so far.

    **Returns:** `(x_next, u_applied, code)`; `u_applied` is zero once failed.
    """
    code = jnp.where(
        (code == SUCCESS) & ~jnp.all(jnp.isfinite(u)), NONFINITE, code
    ).astype(jnp.int32)
    alive = code == SUCCESS
    u = jnp.where(alive, u, 0)
    y, new = step(jnp.where(alive, x, 0), u)
    code = jnp.where(alive, new, code).astype(jnp.int32)
    return jnp.where(code == SUCCESS, y, x), u, code


def bounded_status(y: Real[ArrayLike, "..."], escape_radius: ScalarLike) -> IntScalar:
    """`SUCCESS`, `ESCAPED` (``max |y_i| > escape_radius``) or `NONFINITE` for a new
    state `y`."""
    return jnp.where(
        jnp.all(jnp.isfinite(y)),
        jnp.where(max_abs(y) > escape_radius, ESCAPED, SUCCESS),
        NONFINITE,
    ).astype(jnp.int32)
