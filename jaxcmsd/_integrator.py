"""How a plant is integrated: the `Integrator` (solver, step size control, escape
radius), the one shared by `simulate_plant`, `rollout_plant`, `closed_loop_runs`,
`sweep`, `tune_qr` and the greybox fits, with one default (`Integrator()`: adaptive
`Dopri8`, tolerances by dtype, escape radius 1e3) and one explicit switch to a fixed
step (`Integrator.fixed_step()`); which form of a step it selects (`direct_step`,
`unrolled_step`); the check of its settings (`resolve_integrator`); and the message
for forward-mode differentiation through a reverse-only adjoint
(`forward_mode_hint`). The integration itself is `jaxcmsd._simulate`'s.
"""

import contextlib
from typing import Any

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jax.typing import DTypeLike

from . import _status as st
from ._custom_types import ScalarLike, escape_radius_checked, nonnegative_finite
from ._linalg import max_abs

_DEFAULT_TOLERANCES = {
    # (rtol, atol). Float64 defaults meet the 1e-8 agreement with SciPy DOP853 at
    # rtol=1e-11 on the paper's experiment (tests/test_plant_accuracy.py); float32 ones
    # sit above its rounding floor so that the controller does not chase noise.
    8: (1e-10, 1e-12),
    4: (1e-6, 1e-8),
    2: (1e-3, 1e-4),
}


class Integrator(eqx.Module):
    """How a plant is integrated: solver, step size control, escape radius.

    `Integrator()` is the default everywhere: adaptive `diffrax.Dopri8` with a
    `PIDController` whose tolerances depend on the dtype (``(1e-10, 1e-12)`` in
    float64, ``(1e-6, 1e-8)`` in float32), at most 512 steps per sample interval
    (sampled inputs) or ``max(4096, 64 T)`` in all (continuous forcing), and escape
    radius 1e3. `Integrator.fixed_step()` is the explicit switch to one fixed step per
    sample interval (Tsit5 by default): at the CMSD's ``dt = 0.01 s`` its costs agree
    with the adaptive default to ~1e-13 relative (tested), at a fraction of the time
    and with a cheap reverse-mode gradient, which is what Monte-Carlo sweeps and
    tuning want; it is not error-controlled (its error grows quickly with the sample
    time), so check it against the default at your sample time. Such a step of an
    explicit Runge-Kutta solver (Tsit5, Dopri5, Dopri8, Bosh3, ...) is taken by
    jaxcmsd from the solver's Butcher tableau with its stages unrolled
    (`unroll_stages`, default on): the same method to rounding, faster to run than
    diffrax's step (`benchmarks/adaptive.py` and `benchmarks/tuning.py` measure both),
    differentiable in forward and reverse mode alike, at the price of one traced copy
    of the vector field per stage; `unroll_stages=False` takes diffrax's `solver.step`
    (its stage loop: smaller programs, which compile faster for many-stage methods
    such as Dopri8 under `jax.jacfwd`).

    **Fields:** `solver` (default `Dopri8()`); `stepsize_controller` (default
    `PIDController(rtol, atol)`); `rtol`, `atol` (default by dtype); `max_steps`;
    `adjoint` (default `RecursiveCheckpointAdjoint()`, reverse mode only: `jax.grad`;
    for forward mode, `jax.jacfwd` or optimistix's Jacobians, pass
    `diffrax.ForwardMode()`, which `jax.grad` cannot use; a direct fixed step with
    `unroll_stages` differentiates both ways with the default); `escape_radius`;
    `unroll_stages` (static, default `True`; used only by a direct fixed step).
    """

    solver: diffrax.AbstractSolver | None = None
    stepsize_controller: diffrax.AbstractStepSizeController | None = None
    # (Checked tolerances and radii that are traced are arrays: `resolve_integrator`.)
    rtol: ScalarLike | None = None
    atol: ScalarLike | None = None
    max_steps: int | None = eqx.field(static=True, default=None)
    adjoint: diffrax.AbstractAdjoint | None = None
    escape_radius: ScalarLike = st.ESCAPE_RADIUS
    unroll_stages: bool = eqx.field(static=True, default=True)

    @classmethod
    def fixed_step(
        cls,
        solver: diffrax.AbstractSolver | None = None,
        escape_radius: ScalarLike = st.ESCAPE_RADIUS,
        unroll_stages: bool = True,
    ) -> "Integrator":
        """One fixed step of `solver` (default `diffrax.Tsit5()`) per sample
        interval, taken directly (no adaptive loop); an explicit Runge-Kutta
        solver's stages unrolled unless `unroll_stages=False`."""
        return cls(
            solver=diffrax.Tsit5() if solver is None else solver,
            stepsize_controller=diffrax.ConstantStepSize(),
            max_steps=1,
            escape_radius=escape_radius,
            unroll_stages=bool(unroll_stages),
        )

    def replace(self, **changes: Any) -> "Integrator":
        """A copy with the fields in `changes` that are not `None` replaced."""
        fields = {k: getattr(self, k) for k in self.__dataclass_fields__}
        fields.update({k: v for k, v in changes.items() if v is not None})
        return Integrator(**fields)

    def setup_adjoint(self) -> diffrax.AbstractAdjoint:
        """The adjoint `setup` passes to diffrax (`adjoint`, or the default)."""
        if self.adjoint is None:
            return diffrax.RecursiveCheckpointAdjoint()
        return self.adjoint

    def setup(self, dtype: DTypeLike) -> tuple[diffrax.AbstractSolver, dict[str, Any]]:
        """``(solver, diffeqsolve keywords)`` for states of `dtype`."""
        default_rtol, default_atol = _DEFAULT_TOLERANCES[jnp.dtype(dtype).itemsize]
        controller = self.stepsize_controller
        if controller is None:
            controller = diffrax.PIDController(
                rtol=default_rtol if self.rtol is None else self.rtol,
                atol=default_atol if self.atol is None else self.atol,
            )
        solver = diffrax.Dopri8() if self.solver is None else self.solver
        adjoint = self.setup_adjoint()
        radius = self.escape_radius
        event = diffrax.Event(lambda t, y, args, **kw: max_abs(y) > radius)
        return solver, dict(
            stepsize_controller=controller, adjoint=adjoint, event=event, throw=False
        )


# JAX's message when forward mode meets diffrax's reverse-mode-only adjoint.
_JVP_OF_CUSTOM_VJP = "can't apply forward-mode autodiff (jvp) to a custom_vjp function"


def direct_step(integrator: Integrator) -> bool:
    """Whether `integrator` takes each sample interval as one step of its solver,
    directly (without `diffeqsolve`): one step, a constant step size and the default
    adjoint (the step is then differentiated as `RecursiveCheckpointAdjoint` would
    differentiate one step)."""
    return (
        integrator.max_steps == 1
        and isinstance(integrator.stepsize_controller, diffrax.ConstantStepSize)
        and type(integrator.setup_adjoint()) is diffrax.RecursiveCheckpointAdjoint
    )


def unrolled_step(integrator: Integrator) -> bool:
    """Whether `integrator` takes each sample interval as one step of an explicit
    Runge-Kutta method with its stages unrolled (`_explicit_rk_step`): a direct step
    (`direct_step`) of a diffrax explicit solver with a plain Butcher tableau whose
    step is diffrax's own (a subclass that overrides `init`, `step` or `func` keeps
    its step), and `unroll_stages`."""
    solver = integrator.solver
    return (
        integrator.unroll_stages
        and direct_step(integrator)
        and isinstance(solver, diffrax.AbstractERK)
        and isinstance(solver.tableau, diffrax.ButcherTableau)
        and not solver.tableau.implicit
        and all(
            getattr(type(solver), name) is getattr(diffrax.AbstractRungeKutta, name)
            for name in ("init", "step", "func")
        )
    )


@contextlib.contextmanager
def forward_mode_hint(integrator: Integrator, what: str, sampled: bool = True):
    """Re-raise JAX's bare error for `jax.jacfwd` / `jax.jvp` through a plant
    integrated with a reverse-mode-only adjoint (diffrax's `RecursiveCheckpointAdjoint`,
    the default, or `BacksolveAdjoint`) as one that names the `integrator` argument and
    its fix, `adjoint=diffrax.ForwardMode()`.

    Only that error, and only with a reverse-only adjoint: with a forward-capable one
    (`ForwardMode`, `DirectAdjoint`, `ImplicitAdjoint`) the custom_vjp at fault is
    another (a user's, or jaxcmsd's DARE gradient), and JAX's message stays. The error
    is caught where JAX raises it during the library call, i.e. when the forward
    transformation is applied to a function that calls the library (``jax.jacfwd(f)``,
    ``jax.jvp(f, ...)``). Under ``jax.jit`` around the transformation, or
    ``jax.jacfwd(jax.jit(f))``, JAX raises it later, outside the library, and its own
    message stays (docs/guides/precision-and-speed.md). Nor with sampled inputs
    (`sampled`) taken as unrolled steps (`unrolled_step`): they differentiate forwards
    as they are, so
    the custom_vjp at fault is elsewhere."""
    try:
        yield
    except TypeError as err:
        adjoint = integrator.setup_adjoint()
        reverse_only = isinstance(
            adjoint, (diffrax.RecursiveCheckpointAdjoint, diffrax.BacksolveAdjoint)
        )
        if (
            _JVP_OF_CUSTOM_VJP not in str(err)
            or not reverse_only
            or (sampled and unrolled_step(integrator))
        ):
            raise
        raise TypeError(
            f"{what}: forward-mode differentiation (jax.jacfwd, jax.jvp, or a "
            "solver's forward Jacobian such as optimistix's Levenberg-Marquardt) "
            "through the plant's integration needs a forward-mode adjoint: pass "
            "integrator=Integrator(...).replace(adjoint=diffrax.ForwardMode()) (or "
            "adjoint=diffrax.ForwardMode() where the function takes it). The "
            f"integrator's adjoint, {type(adjoint).__name__}, and "
            "the solver loops it selects differentiate in reverse mode only (jax.grad, "
            "jax.vjp). If the error stays with ForwardMode, another reverse-only "
            "function is on the path (e.g. jaxcmsd.dare's implicit gradient)"
        ) from err


def resolve_integrator(integrator, **overrides) -> Integrator:
    """`integrator` (default `Integrator()`) with the keyword `overrides` that are not
    `None` applied (the per-call solver arguments of `simulate_plant`)."""
    if integrator is None:
        integrator = Integrator()
    elif not isinstance(integrator, Integrator):
        raise ValueError(
            f"integrator must be a jaxcmsd.Integrator, got {type(integrator).__name__}"
        )
    if any(v is not None for v in overrides.values()):
        integrator = integrator.replace(**overrides)
    # The shared checks of these settings (a NaN radius would switch the escape check
    # off, a negative tolerance make the step-size controller accept every step); a
    # traced one comes back with its `eqx.error_if`, and replaces the setting.
    checks = (
        ("escape_radius", lambda v: escape_radius_checked(v, "Integrator")),
        ("rtol", lambda v: nonnegative_finite(v, "rtol")),
        ("atol", lambda v: nonnegative_finite(v, "atol")),
    )
    checked = {}
    for name, check in checks:
        value = getattr(integrator, name)
        if value is not None and (new := check(value)) is not value:
            checked[name] = new
    return integrator.replace(**checked) if checked else integrator
