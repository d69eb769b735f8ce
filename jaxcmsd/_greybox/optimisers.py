"""The optimisers of a gray-box fit, behind one interface: ``minimise(residual,
z0, max_steps) -> (z, history, steps, converged)``.

`fit_parameters(optimizer=)` takes `None` (the default: optimistix's
Levenberg-Marquardt with a bolder trust region, `_lm_solver`), any optimistix
solver of the Gauss-Newton family (`optimistix.LevenbergMarquardt`,
`optimistix.GaussNewton`, `optimistix.Dogleg`, ...; the Jacobian by forward mode),
or an optax `GradientTransformation` (the gradient by reverse mode, the best
iterate kept). `_optimiser` turns that into a `_GaussNewton` or an `_Optax`.
"""

import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

#: What an optimiser's run returns: the solution `(k,)`, the loss after each
#: iteration `(max_steps + 1,)`, the iterations taken and whether it converged.
Run = tuple[Float[Array, " k"], Float[Array, " s"], Int[Array, ""], Bool[Array, ""]]


def _tolerances(dtype, rtol, atol):
    default = (1e-10, 1e-12) if jnp.dtype(dtype).itemsize >= 8 else (1e-5, 1e-7)
    return (default[0] if rtol is None else rtol, default[1] if atol is None else atol)


def _lm_solver(rtol, atol):
    """optimistix's Levenberg-Marquardt with a bolder trust region: its damping
    falls 100-fold after a step that achieves over 75 % of the predicted reduction
    (optimistix's default: 3.5-fold above 99 %), so that it becomes Gauss-Newton
    within a few steps on a well-posed fit, in far fewer iterations to the same
    solution (a rejected step still shrinks the region 4-fold)."""
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    region = optx.ClassicalTrustRegion(high_cutoff=0.75, high_constant=100.0)
    return eqx.tree_at(lambda s: s.search, solver, region)


def _gauss_newton(solver, residual, z0, max_steps: int, rtol, atol):
    """An optimistix Gauss-Newton-family `solver` (Levenberg-Marquardt by default),
    stepped by hand so that the loss of every iteration is kept. Returns ``(z,
    history, steps, converged)``.

    Besides optimistix's own test (an accepted step that changes the parameters and
    the residual by less than ``atol + rtol |.|``), the fit has converged when it
    has *stalled at its rounding floor*: the two steps tried since the last accepted
    one were both rejected, and that step lowered the loss by at most `rtol`
    relative or left every residual within `atol` (an exact fit). At a
    least-squares minimum the predicted reductions fall below the loss's rounding
    error, every further trial is rejected and the trust region shrinks 4-fold at a
    time until optimistix's test passes, iterations that change nothing (the loss
    identical to the last digit)."""
    import optimistix as optx

    fn = eqx.filter_closure_convert(lambda z, args: (residual(z), None), z0, None)
    f_struct, aux_struct = fn.out_struct
    opts, tags = {}, frozenset()
    state = solver.init(fn, z0, None, opts, f_struct, aux_struct, tags)
    dynamic, static = eqx.partition(state, eqx.is_array)
    loss0 = jnp.sum(residual(z0) ** 2)
    history = jnp.full((max_steps + 1,), loss0)
    inf = jnp.asarray(jnp.inf, loss0.dtype)

    def cond(carry):
        _, _, k, done, _, _ = carry
        return (~done) & (k < max_steps)

    def body(carry):
        z, dynamic, k, _, history, drop = carry
        state = eqx.combine(static, dynamic)
        z, state, _ = solver.step(fn, z, None, opts, state, tags)
        done, result = solver.terminate(fn, z, None, opts, state, tags)
        # The loss at the accepted point (optimistix keeps its residual): no extra
        # simulation for the history.
        loss = jnp.sum(state.f_info.residual**2)
        previous = history[k]
        changed = loss < previous
        drop = jnp.where(changed, (previous - loss) / jnp.maximum(previous, 1e-300),
                         drop)  # fmt: skip
        floor = (drop <= rtol) | (jnp.max(jnp.abs(state.f_info.residual)) <= atol)
        stalled = (
            (state.num_accepted_steps >= 2)
            & (state.num_steps_since_acceptance >= 2)
            & floor
        )
        done = done | stalled | (result != optx.RESULTS.successful)
        history = history.at[k + 1].set(loss)
        dynamic = eqx.partition(state, eqx.is_array)[0]
        return z, dynamic, k + 1, done, history, drop

    init = (z0, dynamic, jnp.asarray(0), jnp.asarray(False), history, inf)
    z, _, k, done, history, _ = lax.while_loop(cond, body, init)
    history = jnp.where(jnp.arange(max_steps + 1) > k, history[k], history)
    return z, history, k, done


def _optax(optimizer, residual, z0, max_steps: int):
    """`max_steps` of an optax optimizer on ``sum(residual^2)``; the best iterate
    is kept. Returns ``(z, history, steps, converged)``."""
    import optax

    def loss_fn(z):
        return jnp.sum(residual(z) ** 2)

    def body(carry, _):
        z, opt_state, best, best_loss = carry
        loss, grad = jax.value_and_grad(loss_fn)(z)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        better = jnp.isfinite(loss) & (loss < best_loss)
        best, best_loss = jnp.where(better, z, best), jnp.where(better, loss, best_loss)
        updates, opt_state = optimizer.update(
            grad, opt_state, z, value=loss, grad=grad, value_fn=loss_fn
        )
        return (optax.apply_updates(z, updates), opt_state, best, best_loss), loss

    init = (z0, optimizer.init(z0), z0, jnp.asarray(jnp.inf, z0.dtype))
    (z, _, best, best_loss), losses = lax.scan(body, init, None, length=max_steps)
    last = loss_fn(z)
    best = jnp.where(last < best_loss, z, best)
    history = jnp.concatenate([losses, jnp.minimum(last, best_loss)[None]])
    history = lax.cummin(jnp.where(jnp.isfinite(history), history, jnp.inf))
    return best, history, jnp.asarray(max_steps), jnp.asarray(True)


class _GaussNewton(eqx.Module):
    """An optimistix Gauss-Newton-family solver; `rtol`, `atol` also set the stall
    test of `_gauss_newton`."""

    solver: Any
    rtol: Any
    atol: Any
    max_steps: int = eqx.field(static=True)

    #: Its Jacobian is taken forwards: the fit's integrator becomes forward-mode.
    forward = True

    def minimise(self, residual: Callable, z0: Float[Array, " k"]) -> Run:
        return _gauss_newton(
            self.solver, residual, z0, self.max_steps, self.rtol, self.atol
        )


class _Optax(eqx.Module):
    """An optax `GradientTransformation` (with extra-args support), run for
    `max_steps`."""

    transformation: Any
    max_steps: int = eqx.field(static=True)

    forward = False

    def minimise(self, residual: Callable, z0: Float[Array, " k"]) -> Run:
        return _optax(self.transformation, residual, z0, self.max_steps)


def _optimiser(optimizer, rtol, atol, dtype, max_steps: int):
    """The optimiser of `fit_parameters(optimizer=, rtol=, atol=)`, checked.

    **Raises:** `ValueError` for a string other than the deprecated
    ``"levenberg_marquardt"``, an object that is neither an optimistix Gauss-Newton
    solver nor an optax transformation, or `rtol` / `atol` given with an optimistix
    solver (which has its own)."""
    import optimistix as optx

    if isinstance(optimizer, str) and optimizer == "levenberg_marquardt":
        warnings.warn(
            'fit_parameters(optimizer="levenberg_marquardt") is deprecated and will '
            "be removed in the next release: leave optimizer out (None) for the "
            "default Levenberg-Marquardt, or pass an optimistix solver",
            DeprecationWarning,
            stacklevel=3,
        )
        optimizer = None
    if optimizer is None:
        rtol, atol = _tolerances(dtype, rtol, atol)
        return _GaussNewton(_lm_solver(rtol, atol), rtol, atol, max_steps)
    if isinstance(optimizer, optx.AbstractGaussNewton):
        if rtol is not None or atol is not None:
            raise ValueError(
                "rtol and atol set the default Levenberg-Marquardt; an optimistix "
                f"solver has its own (got rtol={rtol!r}, atol={atol!r} with "
                f"{type(optimizer).__name__})"
            )
        return _GaussNewton(optimizer, optimizer.rtol, optimizer.atol, max_steps)
    if isinstance(optimizer, optx.AbstractMinimiser | optx.AbstractLeastSquaresSolver):
        raise ValueError(
            "optimizer: of the optimistix solvers, the Gauss-Newton family "
            "(LevenbergMarquardt, GaussNewton, Dogleg, IndirectLevenbergMarquardt) is "
            f"supported, got {type(optimizer).__name__}"
        )
    if not (hasattr(optimizer, "init") and hasattr(optimizer, "update")):
        raise ValueError(
            "optimizer must be None (Levenberg-Marquardt), an optimistix "
            "Gauss-Newton solver or an optax GradientTransformation, got "
            f"{optimizer!r}"
        )
    import optax

    return _Optax(optax.with_extra_args_support(optimizer), max_steps)
