"""Adaptive LQR: a self-tuning regulator that identifies and controls in one scan.

At each sample ``k`` the controller, given the state ``x_k``:

1. absorbs the sample ``(psi_{k-1}, x_k)``, ``psi = [x; u]``, into its recursive
   least squares estimate of the linear model ``x_{k+1} = A x_k + B u_k`` (the
   `jaxcmsd.RecursiveLeastSquares` of eq. (7)-(8), with the chosen forgetting mode);
2. every `redesign_every` samples, redesigns ``K`` for the estimated ``(A, B)``:
   `newton_steps` Newton (Hewer) steps of the DARE warm-started from the gain in use
   (`newton_dare`: each a Stein equation ``P = A_c^T P A_c + Q + K^T R K`` solved
   by Smith's doubling, then ``K <- (R + B^T P B)^-1 B^T P A``). From a stabilising
   gain the steps stay stabilising and converge quadratically (Hewer 1971), so a
   slowly moving model needs one or two (each redesign continues the iteration from
   where the last one left it). A result that is not finite, or not certainly
   stabilising for the estimate, is not used: the gain in use is kept and the
   redesign counted in `AdaptiveState.rejected`. (No fallback to a full doubling
   solve from scratch: under `vmap` it would run for every member at every redesign,
   a large part of the loop's time. A rejected redesign is retried
   at the next one, with more data);
3. applies ``u_k = sat(-K x_k + d_k)``, with ``d_k`` the dither.

**Excitation.** Regulation drives the state to zero, and zero regressors carry no
information: with forgetting the information matrix then decays and the estimate
winds up. Two guards, both documented fields: a dither ``d_k`` (independent
``+-dither`` per input and sample, from `key`), which keeps the input exciting, and
a condition monitor that *freezes* the update (no forgetting, no new data) while
``|psi_{k-1}|_2 < min_excitation``. ``forgetting_mode="directional"`` is a third:
it forgets only along directions that are excited.

Everything is plain JAX in the rollout's `lax.scan`: jit-, vmap- and grad-able. The
redesign is a `lax.cond` on the sample counter, which is the same for every member of
a vmapped batch, so it runs only on redesign samples. Gradients flow through the RLS,
the Newton steps and the plant, so the
forgetting factor and the weights can be tuned by gradient descent.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray, Real

from . import _status as st
from ._controllers import AbstractDynamicController, check_u_max
from ._custom_types import ScalarLike, all_finite, checked, is_concrete
from ._dare import sym
from ._linalg import cho_solve, cholesky, inner, matmul, matvec, solve
from ._rls import RecursiveLeastSquares, RLSState
from ._weights import check_weight, weight_is_bad


def _stein(ac, w, doublings: int):
    """``P = A_c^T P A_c + W`` by Smith's doubling, ``P <- P + F^T P F``,
    ``F <- F^2`` from ``(W, A_c)``: ``2^doublings`` terms of the series (small
    products that XLA fuses; under `vmap` far cheaper than an ``n^2`` Kronecker LU).
    The doublings are a `lax.scan`, not a Python loop: the same run time and results
    as the unrolled loop, and a much smaller program to trace and compile.

    Also returns whether ``A_c`` is certainly stable: ``|A_c^(2^doublings)|_F < 1``
    implies ``rho(A_c) < 1`` (the Frobenius norm bounds the spectral radius), and no
    product overflowed. An overflowing product is replaced by zero as it is made,
    so that every value the gradient reads is finite (a rejected solve then has a
    zero, not a NaN, gradient)."""

    def double(carry, _):
        p, f, finite = carry
        p_new, f_new = p + matmul(matmul(f.T, p), f), matmul(f, f)
        ok_p, ok_f = jnp.all(jnp.isfinite(p_new)), jnp.all(jnp.isfinite(f_new))
        p = jnp.where(ok_p, p_new, 0)
        f = jnp.where(ok_f, f_new, 0)
        return (p, f, finite & ok_p & ok_f), None

    (p, f, finite), _ = lax.scan(
        double, (w, ac, jnp.ones((), bool)), None, length=doublings
    )
    stable = finite & (jnp.sqrt(jnp.sum(f * f)) < 1)
    return sym(p), stable


def newton_dare(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"],
    Q: Real[ArrayLike, "n n"],
    R: Real[ArrayLike, "m m"],
    K: Real[ArrayLike, "m n"],
    steps: int | np.integer = 1,
    doublings: int | np.integer = 12,
) -> tuple[Float[Array, "m n"], Float[Array, "n n"], Bool[Array, ""], Bool[Array, ""]]:
    """Newton (Hewer) steps of the DARE ``X = A^T X A - A^T X B (R + B^T X B)^-1
    B^T X A + Q`` from the gain `K` `(m, n)`.

    Each step solves the Stein equation ``X = A_c^T X A_c + Q + K^T R K``,
    ``A_c = A - B K``, by Smith's doubling (`doublings` squarings: exact to rounding
    where ``rho(A_c)^(2^doublings)`` is negligible; with the default 12, 4096
    terms, ``rho`` up to about 0.995 in float64: the CMSD's LQR loop at 0.01 s has
    0.990; for a slower loop `X` is truncated and `converged` is False, and slower
    still stability is not certified, so `ok` is False), then sets
    ``K <- (R + B^T X B)^-1 B^T X A``. One more Stein solve, for the final gain,
    gives the returned `X` and the checks.

    **Returns:** `(K, X, ok, converged)`: the new gain; ``X``, its cost-to-go
    (``X = A_c^T X A_c + Q + K^T R K`` for the new gain: the DARE's solution once
    converged); `ok`, whether both are finite and the given gain and every gain of
    the iteration certainly stabilise the given `A`, `B` (``|(A - B K)^(2^doublings)|_F
    < 1``), as every Newton step from a stabilising gain does, with a cost that never
    grows (Hewer 1971); `converged`, whether `X` also satisfies the DARE to within
    ``tol * max(max|X|, 1)``, `tol` 1e-6 in float64 and 1e-3 in float32. Converges
    quadratically to `jaxcmsd.solve_dare`'s solution from a stabilising `K`;
    differentiable (a fixed number of products and one small solve per step),
    with finite gradients also where `ok` is `False`.

    **Raises:** `ValueError` for shapes that do not fit (`A` `(n, n)`, `B` `(n, m)`,
    `Q` `(n, n)`, `R` `(m, m)`, `K` `(m, n)`), naming them, for a concrete `Q` that
    is not finite, symmetric and positive semi-definite or `R` that is not positive
    definite, and for `steps` or `doublings` that are not ints >= 0.
    """
    for name, value in (("steps", steps), ("doublings", doublings)):
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, np.integer))
            or value < 0
        ):
            raise ValueError(f"newton_dare: {name} must be an int >= 0, got {value!r}")
    a, b, q, r, k = (jnp.asarray(v) for v in (A, B, Q, R, K))
    n = a.shape[0] if a.ndim == 2 else -1
    m = b.shape[1] if b.ndim == 2 else -1
    want = {"A": (n, n), "B": (n, m), "Q": (n, n), "R": (m, m), "K": (m, n)}
    got = {"A": a.shape, "B": b.shape, "Q": q.shape, "R": r.shape, "K": k.shape}
    if n < 1 or m < 1 or got != want:
        raise ValueError(
            "newton_dare needs A (n, n), B (n, m), Q (n, n), R (m, m), K (m, n); got "
            + ", ".join(f"{name} {shape}" for name, shape in got.items())
        )
    dtype = jnp.result_type(a, b, q, r, k, float)
    a, b, q, r, k = (v.astype(dtype) for v in (a, b, q, r, k))
    if is_concrete((q, r)):  # (traced weights: `ok` says what their solve gives)
        check_weight(q, "newton_dare: Q")
        check_weight(r, "newton_dare: R", definite=True)

    # Every gain of the iteration must stabilise (Hewer's theorem needs it of the
    # first; a step from one that does not is no Newton step at all).
    # The small products are `matmul`'s fused sums (see `_stein`).
    def cost_to_go(k):
        """The Stein solve for gain `k`: its ``X`` and whether ``A - B K`` is stable."""
        return _stein(a - matmul(b, k), q + matmul(matmul(k.T, r), k), doublings)

    stable = jnp.ones((), bool)
    for _ in range(steps):
        x, stable_k = cost_to_go(k)
        stable = stable & stable_k
        bx = matmul(b.T, x)
        k = solve(sym(r + matmul(bx, b)), matmul(bx, a))
    x, stable_k = cost_to_go(k)
    stable = stable & stable_k
    bx = matmul(b.T, x)
    bxa = matmul(bx, a)
    gain_term = matmul(bxa.T, solve(sym(r + matmul(bx, b)), bxa))
    resid = matmul(matmul(a.T, x), a) - gain_term + q - x
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    finite = jnp.all(jnp.isfinite(k)) & jnp.all(jnp.isfinite(resid))
    size = jnp.max(jnp.abs(x))
    small = jnp.max(jnp.abs(jnp.where(finite, resid, 0))) <= tol * jnp.maximum(size, 1)
    ok = finite & stable
    return k, x, ok, ok & small


def _bad_dither(d):
    return ~jnp.all(jnp.isfinite(d) & (d >= 0))


class AdaptiveState(eqx.Module):
    """The adaptive law's memory: the RLS state, the gain in use, the last regressor
    ``[x; u]``, and counters of frozen updates and rejected redesigns.

    [`jaxcmsd.AdaptiveLQR`][]'s `init` makes it and its `step` carries it; a run
    returns the final one as `Rollout.controller_state` (with a leading batch axis
    on every array for a batch of runs), and `AdaptiveLQR.model(state)` reads the
    estimate ``(A, B)`` from it.

    **Fields** (``n`` states, ``m`` inputs):

    - `rls`: the [`jaxcmsd.RLSState`][] of the estimate of
      ``theta = [A^T; B^T]``, ``p = n + m`` regressors and ``q = n`` outputs.
    - `gain`: the gain in use, `(m, n)` (`gain0` until a redesign is accepted).
    - `last_regressor`: ``psi = [x; u]`` of the last sample, `(n + m,)` (zeros
      before the first), which the next sample's update absorbs.
    - `frozen`: how many samples' updates the condition monitor froze
      (``|psi|_2 < min_excitation``), an `int32` scalar.
    - `rejected`: how many redesigns were not finite or not certainly stabilising
      for the estimate (the gain in use was kept), an `int32` scalar.
    """

    rls: RLSState
    gain: Float[Array, "m n"]
    last_regressor: Float[Array, " n+m"]
    frozen: Int[Array, ""]
    rejected: Int[Array, ""]


class AdaptiveLQR(AbstractDynamicController):
    """A self-tuning LQR: a controller that identifies and redesigns inside the
    closed loop. At each sample it absorbs the last sample into a recursive
    least-squares estimate of ``x+ = A x + B u`` (`jaxcmsd.RecursiveLeastSquares`);
    every `redesign_every` samples it redesigns its gain by `newton_steps` Newton
    (Hewer) steps of the DARE from the gain in use ([`jaxcmsd.newton_dare`][]),
    keeping the old gain when the result is not finite or not certainly stabilising
    for the estimate; and it applies ``u = sat(-K x + d)`` with a dither ``d``. A
    condition monitor freezes the update while the regressor is below
    `min_excitation`. All of it is plain JAX in the rollout's scan (jit-, vmap- and
    grad-able). The guide: [output feedback and adaptive
    control](../guides/output-feedback.md).

    **Fields:**

    - `theta0` `(n + m, n)`: the prior model, ``x_{k+1}^T = [x_k^T, u_k^T] theta``,
      i.e. ``theta = [A^T; B^T]`` (`AdaptiveLQR.from_model` builds it from ``A``,
      ``B``).
    - `gain0` `(m, n)`: the gain used until the first redesign (e.g. the paper's
      ``K_1``); it should stabilise the plant.
    - `Q` `(n, n)`, `R` `(m, m)`: the design weights: `Q` finite, symmetric and
      positive semi-definite, `R` finite, symmetric and positive definite (as the
      DARE needs them; other weights would make every redesign fail).
    - `forgetting`: ``lam`` in (0, 1]; `p0`: the prior covariance (scalar or
      matrix), as `jaxcmsd.RecursiveLeastSquares`.
    - `dither`: the dither's amplitude, finite and ``>= 0`` (scalar or `(m,)`; 0 for
      none); `key`: its PRNG key.
    - `min_excitation`: the condition monitor's threshold on ``|psi|_2``.
    - `u_max`: input saturation as `jaxcmsd.LinearController` (None: none).
    - static: `forgetting_mode` (``"exponential"``, ``"directional"``,
      ``"regularised"``), `redesign_every` (samples), `newton_steps`.

    Its `Rollout.records` are the gains in use at each sample, `(N, m, n)`; its
    `Rollout.controller_state` the final `AdaptiveState` (the estimate, and the
    counts of frozen updates and rejected redesigns).

    Concrete weights, a dither or `min_excitation` that are not valid, and a prior
    (`theta0`, `gain0`) that is not finite, are a `ValueError` at construction,
    naming them and the value. Traced ones (a controller built under
    `jit` or `vmap`) cannot be refused: its `design_status` is then `DESIGN_FAILED`,
    so that its runs are not made and report that status (finite, held states).

    In `closed_loop_runs`, `sweep` and `region_of_attraction` one controller serves
    every scenario, so every run has the same dither sequence (the scenarios differ
    in their initial states and plants); for independent dithers, `vmap` over
    controllers built with different keys.

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing, Switched

    system, dt = Duffing(), 0.05
    A, B = system.discretise(dt)  # the prior model
    K0 = jc.dlqr(A, B, jnp.eye(2), 0.1 * jnp.eye(1))[0]
    adaptive = jc.AdaptiveLQR.from_model(A, B, K0, jnp.eye(2), 0.1 * jnp.eye(1),
                                         forgetting=0.99, dither=0.05,
                                         key=jax.random.key(0), redesign_every=20)
    heavier = jc.replace_params(system, {"m": 2.0})
    changing = Switched(system, heavier, 5.0)  # the mass doubles at t = 5 s
    x0 = jnp.array([1.0, 0.0])
    run = jc.rollout_plant(changing, adaptive, x0, 400, dt, tol=0.05)
    print(jc.status_name(run.status), run.records.shape)  # gains in use: (400, 1, 2)
    ```
    """

    # p = n + m regressors: a symbolic "n+m" cannot come first, before n, m are bound.
    theta0: Real[ArrayLike, "p n"]
    gain0: Real[ArrayLike, "m n"]
    Q: Real[ArrayLike, "n n"]
    R: Real[ArrayLike, "m m"]
    forgetting: ScalarLike = 1.0
    p0: ScalarLike | Real[ArrayLike, "p p"] = 1.0
    dither: ScalarLike | Real[ArrayLike, " m"] = 0.0
    key: PRNGKeyArray | None = None
    min_excitation: ScalarLike = 0.0
    u_max: ScalarLike | Real[ArrayLike, " m"] | None = None
    forgetting_mode: str = eqx.field(default="exponential", static=True)
    redesign_every: int = eqx.field(default=50, static=True)
    newton_steps: int = eqx.field(default=1, static=True)

    def __check_init__(self):
        theta, k = jnp.shape(self.theta0), jnp.shape(self.gain0)
        if len(k) != 2:
            raise ValueError(f"AdaptiveLQR: gain0 must have shape (m, n), got {k}")
        m, n = k
        if theta != (n + m, n):
            raise ValueError(
                f"AdaptiveLQR: theta0 must have shape ({n + m}, {n}) for a gain of "
                f"shape {k}, got {theta}"
            )
        for name, shape in (("Q", (n, n)), ("R", (m, m))):
            if jnp.shape(getattr(self, name)) != shape:
                raise ValueError(f"AdaptiveLQR: {name} must have shape {shape}, got "
                                 f"{jnp.shape(getattr(self, name))}")  # fmt: skip
        if jnp.shape(self.dither) not in ((), (m,)):
            raise ValueError(
                f"AdaptiveLQR: dither must be a scalar or of shape ({m},), got "
                f"{jnp.shape(self.dither)}"
            )
        for name in ("dither", "min_excitation"):
            if is_concrete(getattr(self, name)):
                checked(getattr(self, name), _bad_dither,
                        f"AdaptiveLQR: {name} must be finite and >= 0")  # fmt: skip
        for name in ("theta0", "gain0"):  # a NaN prior: every redesign rejected
            if is_concrete(getattr(self, name)):
                all_finite(getattr(self, name), f"AdaptiveLQR: {name}")
        for name, definite in (("Q", False), ("R", True)):
            if is_concrete(getattr(self, name)):
                check_weight(getattr(self, name), f"AdaptiveLQR: {name}",
                             definite=definite)  # fmt: skip
        if (self.key is None and is_concrete(self.dither)
                and np.any(np.asarray(self.dither) != 0)):  # fmt: skip
            raise ValueError(
                "AdaptiveLQR: a dither needs a key (key=jax.random.key(...)); with "
                "key=None there would be none"
            )
        if not isinstance(self.redesign_every, int) or self.redesign_every < 1:
            raise ValueError("AdaptiveLQR: redesign_every must be a positive int, got "
                             f"{self.redesign_every!r}")  # fmt: skip
        if not isinstance(self.newton_steps, int) or self.newton_steps < 1:
            raise ValueError("AdaptiveLQR: newton_steps must be a positive int, got "
                             f"{self.newton_steps!r}")  # fmt: skip
        # The RLS configuration checks forgetting, p0 and the mode.
        self._rls()
        check_u_max(self.u_max, m)

    @classmethod
    def from_model(
        cls,
        A: Real[ArrayLike, "n n"],
        B: Real[ArrayLike, "n m"],
        gain0: Real[ArrayLike, "m n"],
        Q: Real[ArrayLike, "n n"],
        R: Real[ArrayLike, "m m"],
        **kwargs: Any,
    ) -> "AdaptiveLQR":
        """From a prior linear model ``x+ = A x + B u``."""
        theta0 = jnp.concatenate([jnp.asarray(A).T, jnp.asarray(B).T], axis=0)
        return cls(theta0, jnp.asarray(gain0), jnp.asarray(Q), jnp.asarray(R),
                   **kwargs)  # fmt: skip

    @property
    def n_states(self) -> int:
        return self.gain0.shape[1]

    @property
    def n_inputs(self) -> int:
        return self.gain0.shape[0]

    def design_status(self) -> Int[Array, ""]:
        """`DESIGN_FAILED` if the weights, the dither, `min_excitation` or the prior
        (`theta0`, `gain0`) are not valid (traced values: concrete ones were refused
        at construction), else `SUCCESS`."""
        values = (self.Q, self.R, self.dither, self.min_excitation, self.theta0,
                  self.gain0)  # fmt: skip
        if is_concrete(values):
            return jnp.asarray(st.SUCCESS, jnp.int32)
        bad = (
            weight_is_bad(jnp.asarray(self.Q))
            | weight_is_bad(jnp.asarray(self.R), definite=True)
            | _bad_dither(jnp.asarray(self.dither))
            | _bad_dither(jnp.asarray(self.min_excitation))
            | ~jnp.all(jnp.isfinite(jnp.asarray(self.theta0)))
            | ~jnp.all(jnp.isfinite(jnp.asarray(self.gain0)))
        )
        return jnp.where(bad, st.DESIGN_FAILED, st.SUCCESS).astype(jnp.int32)

    def _rls(self):
        return RecursiveLeastSquares(
            forgetting=self.forgetting, p0=self.p0, theta0=self.theta0,
            forgetting_mode=self.forgetting_mode,
        )  # fmt: skip

    def init(self, dtype: DTypeLike) -> AdaptiveState:
        n, m = self.n_states, self.n_inputs
        rls = self._rls().init(n + m, n, dtype)
        zero = jnp.zeros((), jnp.int32)
        return AdaptiveState(
            rls, self.gain0.astype(dtype), jnp.zeros(n + m, dtype), zero, zero
        )

    def model(
        self, state: AdaptiveState
    ) -> tuple[Float[Array, "n n"], Float[Array, "n m"]]:
        """The current estimate ``(A, B)`` from an `AdaptiveState`."""
        a, b, _ = self._estimate(state)
        return a, b

    def _estimate(self, state: AdaptiveState):
        """``(A, B, ok)``: the estimate, and whether the information matrix was
        positive definite. Where it is not, the estimate is the prior's shape of
        zeros, computed from the identity (finite values and gradients)."""
        info, vec = state.rls.information, state.rls.information_vector
        ok = jnp.all(jnp.isfinite(cholesky(lax.stop_gradient(info))))
        eye = jnp.eye(info.shape[-1], dtype=info.dtype)
        theta = cho_solve(cholesky(jnp.where(ok, info, eye)), jnp.where(ok, vec, 0))
        n = self.n_states
        return theta[:n].T, theta[n:].T, ok

    def _redesign(self, state: AdaptiveState):
        a, b, estimated = self._estimate(state)
        dtype = a.dtype
        q, r = self.Q.astype(dtype), self.R.astype(dtype)
        k_new, _, ok, _ = newton_dare(a, b, q, r, state.gain, self.newton_steps)
        ok = ok & estimated
        return eqx.tree_at(
            lambda s: (s.gain, s.rejected),
            state,
            (
                jnp.where(ok, k_new, state.gain),
                state.rejected + (~ok).astype(jnp.int32),
            ),
        )

    def step(
        self, k: Int[ArrayLike, ""], x: Real[ArrayLike, " n"], state: AdaptiveState
    ) -> tuple[Float[Array, " m"], AdaptiveState, Float[Array, "m n"]]:
        dtype = x.dtype
        # 1. The sample (psi_{k-1}, x_k), unless it is the first or the monitor
        # freezes the update.
        psi = state.last_regressor
        updated = self._rls().update(state.rls, psi, x)
        excited = (k > 0) & (jnp.sqrt(inner(psi, psi)) >= self.min_excitation)
        rls = jax.tree.map(lambda a, b: jnp.where(excited, a, b), updated, state.rls)
        state = AdaptiveState(
            rls, state.gain, psi, state.frozen + ((k > 0) & ~excited), state.rejected
        )
        # 2. The redesign, on the samples k = M, 2M, ... (a real branch under vmap).
        due = (k > 0) & (k % self.redesign_every == 0)
        state = lax.cond(due, lambda s: self._redesign(s), lambda s: s, state)
        # 3. The input (`matvec`: under vmap the gain is batched, and a batched
        # matrix-vector dot of this size is a slow loop on XLA:CPU).
        u = -matvec(state.gain, x)
        if self.key is not None:
            sign = jax.random.rademacher(
                jax.random.fold_in(self.key, k), (self.n_inputs,), dtype
            )
            u = u + jnp.asarray(self.dither, dtype) * sign
        if self.u_max is not None:
            u_max = jnp.asarray(self.u_max, dtype)
            u = jnp.clip(u, -u_max, u_max)
        state = eqx.tree_at(lambda s: s.last_regressor, state, jnp.concatenate([x, u]))
        return u, state, state.gain
