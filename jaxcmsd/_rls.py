"""Recursive least squares (eq. (5)-(8)), multi-output, with forgetting, compiled.

**Form.** The estimator propagates the *information matrix* ``R_k = P_k^-1`` (eq. (8)
inverted) and the information vector ``b_k = R_k theta_k = R_0 theta_0 + sum psi y^T``
instead of the covariance ``P_k`` and ``theta_k`` of eq. (7). The two are the same
recursion: eq. (7) is the matrix inversion lemma applied to
``R_k = R_{k-1} + psi_k psi_k^T``, and ``theta_k = R_k^-1 b_k`` is, at every k, the
estimate eq. (7) produces (a test checks eq. (7) written out in NumPy). The
information form is chosen because it is robust and fast: ``R`` only ever
*accumulates* positive semi-definite terms (no subtraction that can make it indefinite
after millions of float32 samples), so ``P = R^-1`` is symmetric positive definite by
construction; the update needs no solve (``theta`` is a Cholesky solve, done when it
is asked for: at the checkpoints and at the end; the solves are `jaxcmsd._linalg`'s,
not LAPACK's, which can deadlock when vmapped on CPU).

**Blocks.** ``B`` samples are absorbed at once, ``R <- lam^B R + Psi^T W Psi`` with the
forgetting weights ``W = diag(lam^(B-1-j))``, so the result does not depend on the
block size (only speed and rounding do); ``B = 1`` is the sample-by-sample recursion.

**Forgetting toward the prior.** With ``lam < 1`` the forgotten information is replaced
by the prior's, ``R_k = lam R_{k-1} + psi_k psi_k^T + (1 - lam) R_0`` with
``R_0 = P0^-1``, so that ``P_k <= P0`` in every direction: no covariance wind-up when
the data excite only some directions (the failure of plain exponential forgetting, in
which ``P`` grows as ``lam^-k``; padasip issue #5). For ``lam = 1`` this is plain RLS.

After N samples the estimate is therefore exactly

    theta_N = argmin_theta  sum_k lam^(N-k) |y_k - theta^T psi_k|^2
                           + tr((theta - theta0)^T P0^-1 (theta - theta0)),

which the tests check against a batch solve.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float

from ._custom_types import is_concrete
from ._linalg import cho_solve, cholesky, spd_inverse


class RLSState(NamedTuple):
    """The evolving state of `RecursiveLeastSquares`: the information matrix and
    vector, a sufficient statistic from which the estimate and the covariance follow."""

    information: Float[Array, "p p"]  # R_k = P_k^-1, eq. (8) inverted
    information_vector: Float[Array, "p q"]  # b_k = R_k theta_k
    prior_information: Float[Array, "p p"]  # R_0 = P0^-1 (constant)
    theta0: Float[Array, "p q"]  # the prior estimate (constant)

    @property
    def theta(self) -> Float[Array, "p q"]:
        """The estimate ``theta_k = R_k^-1 b_k`` (a Cholesky solve)."""
        return cho_solve(cholesky(self.information), self.information_vector)

    @property
    def P(self) -> Float[Array, "p p"]:
        """The covariance (gain) matrix of eq. (7)-(8), ``P = R^-1``."""
        return spd_inverse(cholesky(self.information))


def _check_forgetting(forgetting):
    """Trace-time check of a concrete forgetting factor."""
    value = np.asarray(forgetting)
    if value.shape != () or not (0 < float(value) <= 1):
        raise ValueError(f"forgetting must be a scalar in (0, 1], got {forgetting}")


def _valid_forgetting(forgetting):
    lam = jnp.asarray(forgetting)
    return (lam > 0) & (lam <= 1)


class RecursiveLeastSquares(eqx.Module):
    """RLS configuration (eq. (7)); the state is passed in and out (`init`, `update`),
    as diffrax's solvers and optax's transformations do.

    **Fields:**

    - `forgetting`: ``lam`` in (0, 1]; 1 is the paper's RLS.
    - `p0`: initial covariance ``P0``: a positive scalar (``P0 = p0 I``) or a
      symmetric positive definite `(p, p)` matrix.
    - `theta0`: initial estimate `(p, q)`, or `None` for zeros.
    """

    forgetting: Float[Array, ""] | float = 1.0
    p0: Float[Array, "..."] | float = 1e6
    theta0: Float[Array, "p q"] | None = None

    def __check_init__(self):
        # Construction is eager (also in `rls`, before its compiled program), so the
        # concrete values are checked here; traced ones get run-time checks in `init`.
        if is_concrete(self.forgetting):
            _check_forgetting(self.forgetting)
        p0 = self.p0
        if is_concrete(p0) and np.ndim(p0) == 0 and not float(np.asarray(p0)) > 0:
            raise ValueError(f"p0 must be positive, got {p0}")

    def _prior(self, n_params: int, dtype):
        """``R_0 = P0^-1``, with the checks on `p0`."""
        p0 = jnp.asarray(self.p0, dtype)
        eye = jnp.eye(n_params, dtype=dtype)
        if p0.ndim == 0:
            p0 = eqx.error_if(p0, ~(p0 > 0), "p0 must be positive")
            return eye / p0
        if p0.shape != (n_params, n_params):
            raise ValueError(
                f"p0 must be a scalar or of shape ({n_params}, {n_params}), got "
                f"{p0.shape}"
            )
        chol = cholesky(p0)
        asymmetric = jnp.any(jnp.abs(p0 - p0.T) > 1e-6 * jnp.max(jnp.abs(p0)))
        chol = eqx.error_if(
            chol,
            ~jnp.all(jnp.isfinite(chol)) | asymmetric,
            "p0 must be symmetric positive definite",
        )
        return spd_inverse(chol)

    def _theta0(self, n_params: int, n_outputs: int, dtype):
        if self.theta0 is None:
            return jnp.zeros((n_params, n_outputs), dtype)
        theta = jnp.asarray(self.theta0, dtype)
        if theta.shape != (n_params, n_outputs):
            raise ValueError(
                f"theta0 must have shape ({n_params}, {n_outputs}), got {theta.shape}"
            )
        return theta

    def init(self, n_params: int, n_outputs: int, dtype=None) -> RLSState:
        """The state before any sample: ``theta0`` and ``R_0 = P0^-1``.

        **Raises:** `ValueError` for shapes that do not fit `(n_params, n_outputs)` or
        a non-positive scalar `p0`; a run-time error if a matrix `p0` is not
        symmetric positive definite.
        """
        dtype = jnp.result_type(float) if dtype is None else dtype
        theta0 = self._theta0(n_params, n_outputs, dtype)
        r0 = self._prior(n_params, dtype)
        # Value checks live here, outside the per-block loop of `update`; a concrete
        # forgetting factor was already checked at construction.
        if not is_concrete(self.forgetting):
            r0 = eqx.error_if(
                r0, ~_valid_forgetting(self.forgetting), "forgetting must be in (0, 1]"
            )
        return RLSState(r0, r0 @ theta0, r0, theta0)

    def update(self, state: RLSState, psi, y) -> RLSState:
        """Absorb one sample (`psi` `(p,)`, `y` `(q,)`: eq. (7)) or a block of samples
        (`psi` `(B, p)`, `y` `(B, q)`, oldest first).

        **Returns:** the new `RLSState`.
        """
        r = state.information
        psi, y = jnp.asarray(psi, r.dtype), jnp.asarray(y, r.dtype)
        if psi.ndim == 1:
            psi, y = psi[None], y[None]
        p, q = state.information_vector.shape
        if psi.ndim != 2 or psi.shape[1] != p or y.shape != (psi.shape[0], q):
            raise ValueError(
                f"update needs psi (B, {p}) and y (B, {q}); got {psi.shape} and "
                f"{y.shape}"
            )
        return self._absorb(state, psi.shape[0], *self._stats(psi, y))

    def _stats(self, psi, y):
        """``Psi^T W [Psi, Y]`` of a block `(..., B, p)`, `(..., B, q)`: its weighted
        Gram matrix and cross term in one product (the data are read once)."""
        p = psi.shape[-1]
        w = self._weights(psi.shape[-2], psi.dtype)
        weighted = psi if w is None else psi * w[:, None]
        both = jnp.swapaxes(weighted, -1, -2) @ jnp.concatenate([psi, y], axis=-1)
        return both[..., :p], both[..., p:]

    def _weights(self, b: int, dtype):
        """Forgetting weights ``lam^(b-1-j)`` of a block (oldest first); None for 1."""
        if is_concrete(self.forgetting) and float(self.forgetting) == 1.0:
            return None
        lam = jnp.asarray(self.forgetting, dtype)
        return lam ** jnp.arange(b - 1, -1, -1, dtype=dtype)

    def _absorb(self, state: RLSState, length: int, gram, cross) -> RLSState:
        """Absorb a block of `length` samples given its weighted statistics
        ``Psi^T W Psi`` and ``Psi^T W Y`` (which `rls` computes outside its loop)."""
        r, v = state.information, state.information_vector
        r0, theta0 = state.prior_information, state.theta0
        if self._weights(1, r.dtype) is None:
            r = r + gram
            v = v + cross
        else:
            lam_b = jnp.asarray(self.forgetting, r.dtype) ** length
            c = 1.0 - lam_b
            r = lam_b * r + gram + c * r0
            v = lam_b * v + cross + c * (r0 @ theta0)
        return RLSState(0.5 * (r + r.T), v, r0, theta0)


class RLSResult(eqx.Module):
    """What `rls` returns.

    **Fields:** `theta` `(p, q)` and `P` `(p, p)` after all samples; `theta_at`
    `(len(checkpoints), p, q)`, the estimate after the first k samples for each
    checkpoint k; `ok`, a boolean, false if the information matrix stopped being
    numerically positive definite (data too ill-conditioned for the precision); and
    `checkpoints`, the static tuple of sample counts.
    """

    theta: Float[Array, "p q"]
    P: Float[Array, "p p"]
    theta_at: Float[Array, "c p q"]
    ok: Bool[Array, ""]
    checkpoints: tuple[int, ...] = eqx.field(static=True)

    def at(self, k: int):
        """The estimate after k samples, for a checkpoint k."""
        if k not in self.checkpoints:
            raise ValueError(f"{k} is not a checkpoint; have {self.checkpoints}")
        return self.theta_at[self.checkpoints.index(k)]


def _bad_rows(x):
    return ~jnp.all(jnp.isfinite(x), axis=tuple(range(1, x.ndim)))


def _check_concrete_rows(x, name):
    """Eager check (concrete arrays): `ValueError` naming the first bad sample.
    Evaluated now also on data closed over by a jitted function (on which JAX
    operations would otherwise give tracers); a JAX array is reduced where it lives,
    so only one boolean per sample comes back to the host."""
    with jax.ensure_compile_time_eval():
        rows = _bad_rows(jnp.asarray(x))
    bad = np.nonzero(np.asarray(rows))[0]
    if bad.size:
        raise ValueError(
            f"{name} is not finite at sample {int(bad[0])} (and {bad.size - 1} more)"
        )


_NOT_PD = (
    "rls: the information matrix is not numerically positive definite (the "
    "regressors are too ill-conditioned for this precision, or too large; use "
    "float64 or a larger p0^-1); pass throw=False to get a flagged result instead"
)


def _raise_if_failed(outputs, ok, regressors, targets):
    """Under jit: `outputs` (every returned array) with a check that raises if `ok`
    is false, naming the first non-finite sample of the data (found only then,
    inside a `lax.cond`, so a successful run pays nothing for it), or the loss of
    positive definiteness if the data are finite. The check is on all of
    `outputs`, so that none of them can be used without it."""
    n = regressors.shape[0]
    width = max(1, -(-n // 4096))
    starts = range(0, n, width)

    def names(name):
        if width == 1:
            return [f"{name} is not finite at sample {k}" for k in starts]
        return [
            f"{name} is not finite at a sample in [{k}, {min(k + width, n)})"
            for k in starts
        ]

    msgs = (_NOT_PD, *names("regressors"), *names("targets"))
    n_ranges = len(starts)

    def locate():
        bad_x, bad_y = _bad_rows(regressors), _bad_rows(targets)
        index = jnp.where(
            jnp.any(bad_x),
            1 + jnp.argmax(bad_x) // width,
            jnp.where(jnp.any(bad_y), 1 + n_ranges + jnp.argmax(bad_y) // width, 0),
        )
        return jnp.where(ok, 0, index)

    # `unvmap_any` keeps the predicate unbatched under vmap, so the cond stays a cond.
    failed = eqx.internal.unvmap_any(~ok)
    index = lax.cond(failed, locate, lambda: jnp.zeros((), jnp.result_type(int)))
    return eqx.branched_error_if(outputs, ~ok, index, msgs)


def rls(
    regressors,
    targets,
    *,
    forgetting=1.0,
    p0=1e6,
    theta0=None,
    checkpoints=(),
    block_size: int | None = None,
    throw: bool = True,
) -> RLSResult:
    """Run RLS (eq. (7)) over a dataset; jit- and vmap-able.

    **Arguments:**

    - `regressors`: ``psi_k``, shape `(N, p)`.
    - `targets`: ``y_k``, shape `(N, q)` (all outputs share the covariance).
    - `forgetting`: ``lam`` in (0, 1]; with ``lam < 1`` forgotten information is
      replaced by the prior's, so ``P`` never exceeds ``P0`` (no wind-up).
    - `p0`: initial covariance, a positive scalar or an SPD `(p, p)` matrix.
    - `theta0`: initial estimate `(p, q)` (default zeros).
    - `checkpoints`: sample counts k (1 <= k <= N) at which to keep the estimate
      (Table III uses 1000, 2500, 3000).
    - `block_size`: samples absorbed per step of a `lax.scan` (an exact block
      update; 1 is eq. (7) sample by sample). The default `None` absorbs everything
      between two checkpoints at once, as one matrix product, the fastest form. Only
      speed and rounding depend on it.
    - `throw`: if `True` (default) raise when the estimate is not finite: naming the
      first non-finite sample of the data, or saying that the information matrix
      lost positive definiteness in this precision; if `False` return it flagged by
      `.ok = False` instead, so that a vmapped sweep carries on.

    **Returns:** an `RLSResult` with `.theta` `(p, q)`, `.P` `(p, p)` and
    `.theta_at` for the checkpoints.

    **Raises:** `ValueError` at trace time for mismatched lengths or shapes, empty
    data (``N = 0``, ``p = 0`` or ``q = 0``), a forgetting factor outside (0, 1], a
    non-positive scalar `p0` or bad checkpoints, and (for concrete arrays, also
    ones closed over by a jitted function) non-finite data, naming the first bad
    sample; under `jit` the value checks run through `eqx.error_if`, attached to
    every returned array (`theta`, `P`, `theta_at`, `ok`), so that none of them
    is returned unchecked.

    **Batches.** `jax.vmap(rls)` runs many datasets at once. For very large batches
    on CPU, `lax.map(..., batch_size=16)` over the datasets is faster still: it keeps
    each chunk's data in cache between the two products that read it
    (`benchmarks/rls.py` measures both).
    """
    # Whether the data have values now: decided on the arguments as given, since
    # inside a jit trace even a no-op conversion of a closed-over array can trace.
    concrete = is_concrete(regressors) and is_concrete(targets)
    raw = regressors, targets
    regressors, targets = jnp.asarray(regressors), jnp.asarray(targets)
    if regressors.ndim != 2 or targets.ndim != 2:
        raise ValueError(
            f"regressors must be (N, p) and targets (N, q); got {regressors.shape} "
            f"and {targets.shape}"
        )
    if regressors.shape[0] != targets.shape[0]:
        raise ValueError(
            f"regressors and targets need the same length N; got {regressors.shape[0]}"
            f" and {targets.shape[0]}"
        )
    n = regressors.shape[0]
    if n == 0 or regressors.shape[1] == 0 or targets.shape[1] == 0:
        raise ValueError(
            "rls needs at least one sample, one regressor and one target: "
            f"regressors (N, p) and targets (N, q) with N, p, q >= 1; got "
            f"{regressors.shape} and {targets.shape}"
        )
    if block_size is not None:
        if int(block_size) < 1:
            raise ValueError(f"block_size must be >= 1 or None, got {block_size}")
        block_size = int(block_size)  # static in the compiled program, as is `throw`
    checkpoints = tuple(int(k) for k in checkpoints)
    if any(not 1 <= k <= n for k in checkpoints) or list(checkpoints) != sorted(
        set(checkpoints)
    ):
        raise ValueError(
            f"checkpoints must be increasing sample counts in [1, {n}], got "
            f"{checkpoints}"
        )
    est = RecursiveLeastSquares(forgetting, p0, theta0)  # checks concrete values
    dtype = jnp.result_type(float, regressors, targets)
    regressors, targets = regressors.astype(dtype), targets.astype(dtype)
    if throw and concrete:
        _check_concrete_rows(raw[0], "regressors")
        _check_concrete_rows(raw[1], "targets")
    return _rls_compiled(est, regressors, targets, checkpoints, block_size, bool(throw))


@eqx.filter_jit
def _rls_compiled(est, regressors, targets, checkpoints, block_size, throw):
    # One compiled program per (shapes, static configuration): called eagerly, the
    # segments' Cholesky loops would otherwise each compile on their own, every call.
    n, p = regressors.shape
    q = targets.shape[1]
    state = est.init(p, q, regressors.dtype)

    saved, start = [], 0
    for end in checkpoints + (n,):
        state = _run_segment(
            est, state, regressors[start:end], targets[start:end], block_size
        )
        saved.append(state.theta)
        start = end
    theta_at = (
        jnp.stack(saved[: len(checkpoints)])
        if checkpoints
        else jnp.zeros((0, p, q), regressors.dtype)
    )
    theta, P = saved[-1], state.P
    # Non-finite data always reach the information matrix or vector (NaN and inf
    # survive the sums: 0 * inf = NaN), so this one check also catches them.
    ok = jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(P))
    if checkpoints:
        ok = ok & jnp.all(jnp.isfinite(theta_at))
    if throw:
        theta, P, theta_at, ok = _raise_if_failed(
            (theta, P, theta_at, ok), ok, regressors, targets
        )
    return RLSResult(theta, P, theta_at, ok, checkpoints)


def _run_segment(est, state, psi, y, block):
    length = psi.shape[0]
    if block is None or block >= length:
        return est.update(state, psi, y)
    n_blocks, rest = divmod(length, int(block))
    head = n_blocks * block
    psi_b = psi[:head].reshape(n_blocks, block, -1)
    y_b = y[:head].reshape(n_blocks, block, -1)
    # The statistics of all blocks in one batched product: the flops leave the
    # sequential loop, which keeps only the p x p recursion.
    grams, crosses = est._stats(psi_b, y_b)
    state, _ = lax.scan(
        lambda s, gc: (est._absorb(s, block, *gc), None), state, (grams, crosses)
    )
    if rest:
        state = est.update(state, psi[head:], y[head:])
    return state
