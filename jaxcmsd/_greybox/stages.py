"""The stages of one gray-box fit, inside the compiled `fit._fit`: single shooting
(`_single_stage`), multiple shooting (`_shooting_stage`), the single-shooting
refinement of a shooting solution (`_polish_stage`), and the result with its
uncertainty (`_result`). `_Fitter` holds what they share; each stage returns a
`_Stage`."""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import _status as st
from .covariance import _assess, _identifiability
from .parametrisation import _with_values
from .results import Identifiability, ParameterFit
from .shooting import MultipleShooting, _segments, _shoot, _ShootingContext


class _Stage(NamedTuple):
    """What a stage found: `z` its solution (the first `q` entries the transformed
    parameters), the optimiser's run, the weighted residual over the record, the
    status of the simulation, the fitted system and initial state, and the
    covariance over `z` with its undetermined entries."""

    z: Float[Array, " k"]
    history: Float[Array, " s"]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]
    err: Float[Array, "T ny"]
    code: Int[Array, ""]
    fitted: Any
    start: Float[Array, " n"]
    cov_z: Float[Array, "k k"]
    undetermined: Bool[Array, " k"]
    ident: Identifiability
    n_fitted: Any
    x0_var: Float[Array, " n"] | None
    x0_bad: Bool[Array, " n"] | None
    polished: Bool[Array, ""]


class _Fitter:
    """What the stages of one fit share: the system and data, the fitted entries
    and their transform, the initial state (and its scale when it is fitted), the
    optimiser and the integrators (`forward`: the forward-mode one, for
    Jacobians)."""

    def __init__(self, system, problem, free, shapes, names, transform, x0, fit_x0,
                 optimiser, integrator, forward):  # fmt: skip
        self.system, self.problem, self.transform = system, problem, transform
        self.free, self.shapes, self.names = free, shapes, names
        self.x0, self.fit_x0 = x0, fit_x0
        self.optimiser, self.integrator, self.forward = optimiser, integrator, forward
        self.dtype = problem.y.dtype
        self.n, self.q, self.T = system.n_states, transform.p0.shape[0], problem.n_times
        x_data = problem.x_data
        spread = None if x_data is None else jnp.std(x_data, axis=0)
        scale = jnp.maximum(
            jnp.abs(x0), jnp.ones_like(x0) if spread is None else spread
        )
        self.x_scale = jnp.maximum(scale, jnp.asarray(1e-6, self.dtype))

    @property
    def n_single(self) -> int:
        """The entries of a single-shooting `z`: the parameters, and the initial
        state when it is fitted."""
        return self.q + (self.n if self.fit_x0 else 0)

    def system_of(self, z_p):
        return _with_values(self.system, self.free, self.shapes, self.transform(z_p))

    def run(self, residual, z0):
        return self.optimiser.minimise(residual, z0)

    def identifiability(self, jac, z) -> Identifiability:
        q = self.q
        return _identifiability(self.names, jac[:, :q], z[:q], self.transform)

    def single(self, z, integrator=None):
        """Single shooting at `z`: the weighted error `(T, ny)`, the status, the
        system and the initial state."""
        integrator = self.integrator if integrator is None else integrator
        system = self.system_of(z[: self.q])
        start = self.x0 + self.x_scale * z[self.q :] if self.fit_x0 else self.x0
        problem = self.problem
        xs, code = problem.simulate(system, start, 0, self.T - 1, integrator)
        err = (problem.outputs(system, xs) - problem.y) * problem.weights
        return err, code, system, start

    def single_residual(self, z, integrator=None):
        return self.single(z, integrator)[0].reshape(-1)

    def single_assessed(self, z):
        """The run at `z` and ``(cov, undetermined, jac, M)`` of its residual. The
        run and its Jacobian come from one forward pass where the fit's integrator
        is the forward-mode one (a Gauss-Newton optimiser): a separate run would be
        another copy of the simulation in the compiled program. An optax fit runs
        its own integrator, as it was fitted with."""
        if not self.optimiser.forward:
            assessed = _assess(
                lambda z: (self.single_residual(z, self.forward), None), z
            )
            return self.single(z), assessed[:4]

        def with_run(z):
            err, code, _, start = self.single(z, self.forward)
            return err.reshape(-1), (err, code, start)

        cov, bad, jac, m_res, (err, code, start) = _assess(with_run, z)
        return (err, code, self.system_of(z[: self.q]), start), (cov, bad, jac, m_res)


def _single_stage(f: _Fitter) -> _Stage:
    """Single shooting from the initial guess."""
    q = f.q
    z, history, steps, converged = f.run(
        f.single_residual, jnp.zeros((f.n_single,), f.dtype)
    )
    (err, code, fitted, start), (cov_z, undetermined, jac, _) = f.single_assessed(z)
    return _Stage(
        z, history, steps, converged, err, code, fitted, start, cov_z, undetermined,
        ident=f.identifiability(jac, z),
        n_fitted=f.n_single,
        x0_var=jnp.diagonal(cov_z)[q:] * f.x_scale**2 if f.fit_x0 else None,
        x0_bad=undetermined[q:] if f.fit_x0 else None,
        polished=jnp.asarray(True),
    )  # fmt: skip


def _segment_starts(f: _Fitter, starts: np.ndarray):
    """The segments' initial states `(S, n)`: the measured states where the data
    have them, else a run at the initial guess (held finite if it escapes); and the
    range of each state `(n,)`, the scale of the continuity defects."""
    problem = f.problem
    if problem.x_data is None:
        data_states, _ = problem.simulate(f.system, f.x0, 0, f.T - 1, f.integrator)
        s_init = data_states[starts]
        if problem.indices is not None:
            idx = np.asarray(problem.indices)
            s_init = s_init.at[:, idx].set(problem.y[starts])
    else:
        data_states = problem.x_data
        s_init = data_states[starts]
    s_init = s_init.at[0].set(f.x0)
    scale = jnp.maximum(
        jnp.max(data_states, 0) - jnp.min(data_states, 0), jnp.asarray(1e-6, f.dtype)
    )
    return s_init, scale


def _shooting_stage(f: _Fitter, shooting: MultipleShooting) -> _Stage:
    """Multiple shooting: every segment from its own fitted state, continuity by a
    penalty (see `MultipleShooting`)."""
    q, n, problem = f.q, f.n, f.problem
    starts, mask, nxt, length = _segments(f.T, shooting.segment_length)
    n_seg = len(starts)
    s_init, scale = _segment_starts(f, starts)
    # The penalty in units of the weighted data: a defect of the size of a state's
    # range weighs like `continuity` samples of typical output error.
    c_weight = (
        jnp.sqrt(shooting.continuity)
        * jnp.mean(problem.weights * jnp.std(problem.y, 0))
        / scale
    )
    windows = jnp.asarray(starts[:, None] + np.arange(length + 1)[None, :])
    y_seg, m_seg = problem.y[windows], jnp.asarray(mask)
    ctx = _ShootingContext(
        f.system, problem, f.transform, jnp.asarray(starts), jnp.asarray(nxt), f.forward
    )
    static = (f.free, f.shapes, length)

    def parts(z):
        s = s_init + scale * z[q:].reshape(n_seg, n)
        s = s if f.fit_x0 else s.at[0].set(f.x0)
        ys, ends = _shoot(z[:q], s, ctx, static=static)  # (S, L+1, ny), (S, n)
        err = (ys - y_seg) * problem.weights * m_seg[..., None]
        return err, (ends[:-1] - s[1:]) * c_weight, s

    def residual(z):
        err, defects, _ = parts(z)
        return jnp.concatenate([err.reshape(-1), defects.reshape(-1)])

    zs, history, steps, converged = f.run(
        residual, jnp.zeros((q + n * n_seg,), f.dtype)
    )
    err_s, _, s_fit = parts(zs)
    fitted = f.system_of(zs[:q])
    # The shooting residual on the record: each sample from its own segment.
    flat = err_s.reshape(-1, err_s.shape[-1])
    err = jnp.zeros_like(problem.y).at[windows.reshape(-1)].add(flat)
    cov_s, und_s, jac_s, _, _ = _assess(lambda z: (residual(z), None), zs)
    # The segments' own statuses at the solution (a failed one holds its states, so
    # the residual alone would not say).
    codes = jax.vmap(
        lambda t0, s_j: problem.simulate(fitted, s_j, t0, length, f.integrator)[1]
    )(jnp.asarray(starts), s_fit)
    seg0 = slice(q, q + n)
    return _Stage(
        zs[:q], history, steps, converged, err, jnp.max(codes).astype(jnp.int32),
        fitted, s_fit[0], cov_s, und_s,
        ident=f.identifiability(jac_s, zs),
        n_fitted=q + n * n_seg - (0 if f.fit_x0 else n),
        x0_var=jnp.diagonal(cov_s)[seg0] * scale**2,
        x0_bad=und_s[seg0],
        polished=jnp.asarray(False),
    )  # fmt: skip


def _polish_stage(f: _Fitter, shot: _Stage) -> _Stage:
    """Single shooting over the whole record from the shooting solution `shot`; its
    result is kept where that run succeeds and does not fit worse, else `shot`."""
    q = f.q
    from_x0 = (shot.start - f.x0) / f.x_scale if f.fit_x0 else jnp.zeros((0,), f.dtype)
    z_ms = jnp.concatenate([shot.z, from_x0])
    z_p, history, steps, converged = f.run(f.single_residual, z_ms)
    (err, code, fitted, start), (cov, und, jac, _) = f.single_assessed(z_p)
    err_ms, code_ms, _, _ = f.single(z_ms)
    base = jnp.where(code_ms == st.SUCCESS, jnp.sum(err_ms**2), jnp.inf)
    keep = (code == st.SUCCESS) & (jnp.sum(err**2) <= base)
    ident = f.identifiability(jac, z_p)

    def pick(a, b):
        return jax.tree.map(lambda u, v: jnp.where(keep, u, v), a, b)

    x0_var, x0_bad = shot.x0_var, shot.x0_bad
    if f.fit_x0:
        x0_var = pick(jnp.diagonal(cov)[q:] * f.x_scale**2, x0_var)
        x0_bad = pick(und[q:], x0_bad)
    return _Stage(
        z=pick(z_p[:q], shot.z),
        history=pick(history, shot.history),
        steps=jnp.where(keep, shot.steps + steps, shot.steps),
        converged=pick(converged, shot.converged),
        err=pick(err, shot.err),
        code=jnp.where(keep, code, shot.code),
        fitted=pick(fitted, shot.fitted),
        start=pick(start, shot.start),
        cov_z=pick(cov[:q, :q], shot.cov_z[:q, :q]),
        undetermined=pick(und[:q], shot.undetermined[:q]),
        ident=pick(ident, shot.ident),
        n_fitted=jnp.where(keep, f.n_single, shot.n_fitted),
        x0_var=x0_var,
        x0_bad=x0_bad,
        polished=keep,
    )


def _result(f: _Fitter, stage: _Stage, method: str) -> ParameterFit:
    """The `ParameterFit` of `stage`: the covariance mapped to the natural
    parameters by the transform's derivative (the delta method), the noise level
    and the status."""
    q, problem = f.q, f.problem
    z = stage.z[:q]
    dp = jax.jacfwd(f.transform)(z).diagonal()
    cov = stage.cov_z[:q, :q] * dp[:, None] * dp[None, :]
    bad = stage.undetermined[:q]
    cov = jnp.where(bad[:, None] | bad[None, :], jnp.inf, cov)
    if f.fit_x0:
        x0_se = jnp.sqrt(jnp.where(stage.x0_bad, jnp.inf, stage.x0_var))
    else:
        x0_se = jnp.zeros((f.n,), f.dtype)
    err = stage.err
    raw = err / jnp.where(problem.weights > 0, problem.weights, 1.0)
    dof = jnp.maximum(err.size - stage.n_fitted, 1)
    status = jnp.where(
        stage.code != st.SUCCESS,
        stage.code,
        jnp.where(stage.converged, st.SUCCESS, st.NOT_CONVERGED),
    ).astype(jnp.int32)
    return ParameterFit(
        system=stage.fitted,
        x0=stage.start,
        names=f.names,
        values=f.transform(z),
        covariance=cov,
        x0_stderr=x0_se,
        residual=err,
        rmse=jnp.sqrt(jnp.mean(raw**2, axis=0)),
        noise_std=jnp.sqrt(jnp.sum(err**2) / dof),
        history=stage.history,
        num_steps=jnp.asarray(stage.steps, jnp.int32),
        identifiability=stage.ident,
        method=method,
        polished=stage.polished,
        status=status,
    )
