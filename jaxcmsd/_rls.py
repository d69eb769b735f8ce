"""Recursive least squares (eq. (5)-(8)), multi-output, with forgetting, compiled.

**Form.** The estimator propagates the *information matrix* ``R_k = P_k^-1`` (eq. (8)
inverted) and the information vector ``b_k = R_k theta_k`` instead of the covariance
``P_k`` and ``theta_k`` of eq. (7). The two are the same recursion: eq. (7)-(8) with
forgetting ``lam``, with ``P = P_{k-1}`` and ``psi = psi_k``,

    P_k = (P - P psi psi^T P / (lam + psi^T P psi)) / lam,

is the matrix inversion lemma applied to ``R_k = lam R_{k-1} + psi_k psi_k^T`` (and
``b_k = lam b_{k-1} + psi_k y_k^T``), and ``theta_k = R_k^-1 b_k`` is, at every k, the
estimate eq. (7) produces (a test checks eq. (7)-(8) written out in NumPy). The
information form is chosen because it is robust and fast: ``R`` is only ever scaled by
``lam > 0`` and *accumulates* positive semi-definite terms (no subtraction that can
make it indefinite after millions of float32 samples; directional forgetting, below,
subtracts one bounded term), so ``P = R^-1`` is symmetric positive definite by
construction; the update needs no solve (``theta`` is a Cholesky solve, done when it
is asked for: at the checkpoints and at the end; the solves are `jaxcmsd._linalg`'s,
not LAPACK's, which can deadlock when vmapped on CPU).

**Blocks.** ``B`` samples are absorbed at once, ``R <- lam^B R + Psi^T W Psi`` with the
forgetting weights ``W = diag(lam^(B-1-j))``, so the result does not depend on the
block size (only speed and rounding do); ``B = 1`` is the sample-by-sample recursion.

**Forgetting modes** (`forgetting_mode`; all three are plain RLS for ``lam = 1``):

- ``"exponential"`` (the default): eq. (7)-(8) exactly, as above. After N samples

      theta_N = argmin_theta  sum_k lam^(N-k) |y_k - theta^T psi_k|^2
                             + lam^N tr((theta - theta0)^T P0^-1 (theta - theta0)),

  the exponentially weighted least-squares solution with the prior discounted like
  the oldest sample (the tests check it against a batch solve, and against padasip's
  `FilterRLS`). Use it when the data keep exciting every direction of ``theta``. If
  they do not, the information along the unexcited directions decays as ``lam^k``
  (``P`` grows as ``lam^-k``: covariance wind-up, padasip issue #5) until ``R`` is no
  longer numerically positive definite, which is reported (an error, or ``ok=False``
  with ``throw=False``), never returned as a silent NaN.
- ``"directional"``: forgetting only along the excited direction (Kulhavý's
  directional forgetting, in the information-matrix decomposition of Cao and
  Schwartz, Automatica 36 (2000) 1725-1731). Before ``psi_k`` is absorbed, the
  information splits into the part that ``psi_k`` excites,
  ``R psi psi^T R / (psi^T R psi)`` (rank one), and the rest, which ``psi_k`` does not
  see; a fraction ``1 - lam`` of the first part only is forgotten:

      R' = R - (1 - lam) R psi psi^T R / (psi^T R psi),
      b' = R' theta_{k-1} = b - (1 - lam) R psi (psi^T b) / (psi^T R psi),
      R_k = R' + psi psi^T,   b_k = b' + psi y_k^T.

  Forgetting does not move the estimate (``b' = R' theta_{k-1}``), ``R'`` is a sum of
  the untouched part and ``lam`` times the excited one (positive semi-definite), and
  information that no sample excites is never forgotten: ``P`` stays bounded (no
  wind-up) without bias along the excited directions. Use it for tracking with
  forgetting when the excitation is poor (closed loop, set-point operation). It is
  inherently sample by sample (``block_size`` is ignored: a `lax.scan` over samples).
- ``"regularised"``: the forgotten information is replaced by the prior's,
  ``R_k = lam R_{k-1} + psi_k psi_k^T + (1 - lam) R_0`` (``R_0 = P0^-1``), so that
  ``P_k <= P0`` in every direction; after N samples

      theta_N = argmin_theta  sum_k lam^(N-k) |y_k - theta^T psi_k|^2
                             + tr((theta - theta0)^T P0^-1 (theta - theta0)).

  It never winds up and is as fast as ``"exponential"``, but the prior is never
  forgotten, so the estimate is biased toward ``theta0``: with ``P0 = I`` and
  ``lam = 0.99`` a well-excited parameter comes out about 1 % short. Use it with a
  weak prior (large ``P0``), or when a bounded ``P`` matters more than that bias.

**Directional forgetting in floating point.** The excited part
``R psi psi^T R / (psi^T R psi)`` does not depend on the length of ``psi``, so it is
formed from ``u = psi / max|psi_i|``: no overflow or underflow for regressors of any
scale. Its rank-one term is ``c r r^T`` with ``r = R u``, ``c = (1 - lam) / u^T R u``:
``r_i r_j = r_j r_i`` in IEEE arithmetic, so ``R`` stays exactly symmetric. Where
``u^T R u <= p eps tr(R) |u|^2`` it has no significant digits (``psi`` sees no
information above rounding, e.g. with ``P0 = inf`` before the first sample) and
nothing is forgotten. Only a fraction ``1 - lam`` of a part that is positive
semi-definite in exact arithmetic is subtracted, so ``R`` stays positive definite to
rounding whenever the data and prior are well conditioned for the precision.
"""

from collections.abc import Iterable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, DTypeLike, Float, Real

from ._custom_types import ScalarLike, is_concrete
from ._linalg import cho_solve, cholesky, spd_inverse


class RLSState(NamedTuple):
    """The evolving state of `RecursiveLeastSquares`: the information matrix and
    vector, a sufficient statistic from which the estimate and the covariance follow.

    [`jaxcmsd.RecursiveLeastSquares`][]'s `init` makes it and its `update` returns
    the next one; a `NamedTuple` of arrays, so it is a pytree (carried through a
    `lax.scan`, vmapped with a leading batch axis on every field).

    **Fields** (``p`` regressors, ``q`` outputs):

    - `information`: ``R_k = P_k^-1`` (eq. (8) inverted), `(p, p)`, symmetric
      positive definite while the estimate is well posed.
    - `information_vector`: ``b_k = R_k theta_k``, `(p, q)`.
    - `prior_information`: ``R_0 = P0^-1``, `(p, p)` (constant; the
      ``"regularised"`` forgetting mode adds back a share of it).
    - `theta0`: the prior estimate, `(p, q)` (constant).

    **Properties:** `theta`, the estimate ``theta_k = R_k^-1 b_k`` `(p, q)`, and
    `P`, the covariance (gain) matrix ``P_k = R_k^-1`` `(p, p)`; each a Cholesky
    factorisation of `information`, computed when read. Where `information` is not
    numerically positive definite they hold NaN (nothing raises).
    """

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


FORGETTING_MODES = ("exponential", "directional", "regularised")


def _check_forgetting_mode(mode):
    """Trace-time check of the (static) forgetting mode."""
    if not isinstance(mode, str) or mode not in FORGETTING_MODES:
        raise ValueError(
            "forgetting_mode must be one of 'exponential', 'directional' or "
            f"'regularised', got {mode!r}"
        )


def _valid_forgetting(forgetting):
    lam = jnp.asarray(forgetting)
    return (lam > 0) & (lam <= 1)


class RecursiveLeastSquares(eqx.Module):
    """RLS configuration (eq. (7)); the state is passed in and out (`init`, `update`),
    as diffrax's solvers and optax's transformations do.

    **Fields:**

    - `forgetting`: ``lam`` in (0, 1]; 1 is the paper's RLS without forgetting.
    - `p0`: initial covariance ``P0``: a positive scalar (``P0 = p0 I``) or a
      symmetric positive definite `(p, p)` matrix.
    - `theta0`: initial estimate `(p, q)`, or `None` for zeros.
    - `forgetting_mode` (static): how ``lam < 1`` forgets: ``"exponential"`` (the
      default, eq. (7)-(8)), ``"directional"`` (only along the excited directions)
      or ``"regularised"`` (toward the prior), as for [`jaxcmsd.rls`][] (when to use
      which: [identification from states](../guides/identification.md)).
    """

    forgetting: ScalarLike = 1.0
    p0: ScalarLike | Real[ArrayLike, "p p"] = 1e6
    theta0: Real[ArrayLike, "p q"] | None = None
    forgetting_mode: str = eqx.field(default="exponential", static=True)

    def __check_init__(self):
        # Construction is eager (also in `rls`, before its compiled program), so the
        # concrete values are checked here; traced ones get run-time checks in `init`.
        _check_forgetting_mode(self.forgetting_mode)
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

    def init(
        self, n_params: int, n_outputs: int, dtype: DTypeLike | None = None
    ) -> RLSState:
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

    def update(
        self,
        state: RLSState,
        psi: Real[ArrayLike, "*B p"],
        y: Real[ArrayLike, "*B q"],
    ) -> RLSState:
        """Absorb one sample (`psi` `(p,)`, `y` `(q,)`: eq. (7)-(8)) or a block of
        samples (`psi` `(B, p)`, `y` `(B, q)`, oldest first; with directional
        forgetting they are absorbed one by one, in a `lax.scan`).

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
        if self._per_sample():
            return self._absorb_each(state, psi, y)
        return self._absorb(state, psi.shape[0], *self._stats(psi, y))

    def _plain(self) -> bool:
        """Whether this is plain RLS known at trace time (a concrete ``lam = 1``)."""
        return is_concrete(self.forgetting) and float(self.forgetting) == 1.0

    def _per_sample(self) -> bool:
        """Whether samples must be absorbed one by one (directional forgetting)."""
        return self.forgetting_mode == "directional" and not self._plain()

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
        if self._plain():
            return None
        lam = jnp.asarray(self.forgetting, dtype)
        return lam ** jnp.arange(b - 1, -1, -1, dtype=dtype)

    def _absorb(self, state: RLSState, length: int, gram, cross) -> RLSState:
        """Absorb a block of `length` samples given its weighted statistics
        ``Psi^T W Psi`` and ``Psi^T W Y`` (which `rls` computes outside its loop);
        not for directional forgetting, which is per sample (`_absorb_each`)."""
        r, v = state.information, state.information_vector
        r0, theta0 = state.prior_information, state.theta0
        if self._plain():
            r = r + gram
            v = v + cross
        elif self.forgetting_mode == "regularised":
            lam_b = jnp.asarray(self.forgetting, r.dtype) ** length
            c = 1.0 - lam_b
            r = lam_b * r + gram + c * r0
            v = lam_b * v + cross + c * (r0 @ theta0)
        elif self.forgetting_mode == "exponential":
            # Eq. (7)-(8) in information form: R_k = lam R_{k-1} + psi psi^T.
            lam_b = jnp.asarray(self.forgetting, r.dtype) ** length
            r = lam_b * r + gram
            v = lam_b * v + cross
        else:
            raise AssertionError("directional forgetting is absorbed per sample")
        return RLSState(0.5 * (r + r.T), v, r0, theta0)

    def _absorb_each(self, state: RLSState, psi, y) -> RLSState:
        """Absorb the samples `psi` `(B, p)`, `y` `(B, q)` one by one (a scan)."""

        def step(s, sample):
            return self._absorb_directional(s, *sample), None

        state, _ = lax.scan(step, state, (psi, y))
        return state

    def _absorb_directional(self, state: RLSState, psi, y) -> RLSState:
        """One sample with directional forgetting (module docstring): forget a
        fraction ``1 - lam`` of the information that `psi` excites, then absorb it."""
        r, v = state.information, state.information_vector
        dtype = r.dtype
        lam = jnp.asarray(self.forgetting, dtype)
        # The excited part R psi psi^T R / (psi^T R psi) is invariant to the length
        # of psi: form it from psi scaled to max |u_i| = 1 (no overflow, underflow).
        scale = jnp.max(jnp.abs(psi))
        u = psi / jnp.where(scale > 0, scale, 1)
        ru = r @ u
        s = u @ ru
        # Below this, u^T R u is rounding only: nothing to forget along psi (the
        # double `where` keeps the gradient finite there, and for lam = 1).
        floor = r.shape[0] * jnp.finfo(dtype).eps * jnp.trace(r) * (u @ u)
        excited = s > floor
        c = jnp.where(excited, (1 - lam) / jnp.where(excited, s, 1), 0)
        # r_i r_j is r_j r_i exactly, so R stays exactly symmetric.
        r = r - c * (ru[:, None] * ru[None, :]) + psi[:, None] * psi[None, :]
        v = v - (c * ru)[:, None] * (u @ v)[None, :] + psi[:, None] * y[None, :]
        return RLSState(r, v, state.prior_information, state.theta0)


class RLSResult(eqx.Module):
    """What `rls` returns.

    **Fields:** `theta` `(p, q)` and `P` `(p, p)` after all samples; `theta_at`
    `(len(checkpoints), p, q)`, the estimate after the first k samples for each
    checkpoint k; `ok`, a boolean, false if the information matrix stopped being
    numerically positive definite (data too ill-conditioned for the precision, or
    covariance wind-up under exponential forgetting) or the data were not finite;
    and `checkpoints`, the static tuple of sample counts.
    """

    theta: Float[Array, "p q"]
    P: Float[Array, "p p"]
    theta_at: Float[Array, "c p q"]
    ok: Bool[Array, ""]
    checkpoints: tuple[int, ...] = eqx.field(static=True)

    def at(self, k: int) -> Float[Array, "p q"]:
        """The estimate after k samples, for a checkpoint k."""
        if k not in self.checkpoints:
            raise ValueError(f"{k} is not a checkpoint; have {self.checkpoints}")
        return self.theta_at[self.checkpoints.index(k)]


@jax.jit  # one program per shape (eagerly: three)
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
    "float64 or a larger p0^-1; with forgetting < 1 and data that do not excite "
    "every direction, the covariance wound up: use forgetting_mode='directional' or "
    "'regularised'); pass throw=False to get a flagged result instead"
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
    regressors: Real[ArrayLike, "N p"],
    targets: Real[ArrayLike, "N q"],
    *,
    forgetting: ScalarLike = 1.0,
    p0: ScalarLike | Real[ArrayLike, "p p"] = 1e6,
    theta0: Real[ArrayLike, "p q"] | None = None,
    checkpoints: Iterable[int | np.integer] = (),
    block_size: int | None = None,
    throw: bool = True,
    forgetting_mode: str = "exponential",
) -> RLSResult:
    """Run RLS (eq. (7)-(8)) over a dataset; jit-, vmap- and grad-able.

    **Arguments:**

    - `regressors`: ``psi_k``, shape `(N, p)`.
    - `targets`: ``y_k``, shape `(N, q)` (all outputs share the covariance).
    - `forgetting`: ``lam`` in (0, 1] (may be traced); 1 is plain RLS, in every
      `forgetting_mode`.
    - `p0`: initial covariance, a positive scalar or an SPD `(p, p)` matrix.
    - `theta0`: initial estimate `(p, q)` (default zeros).
    - `checkpoints`: sample counts k (1 <= k <= N) at which to keep the estimate
      (Table III uses 1000, 2500, 3000).
    - `block_size`: samples absorbed per step of a `lax.scan` (an exact block
      update; 1 is eq. (7) sample by sample). The default `None` absorbs everything
      between two checkpoints at once, as one matrix product, the fastest form. Only
      speed and rounding depend on it. Ignored by directional forgetting, which
      absorbs one sample per step.
    - `throw`: if `True` (default) raise when the estimate is not finite: naming the
      first non-finite sample of the data, or saying that the information matrix
      lost positive definiteness in this precision; if `False` return it flagged by
      `.ok = False` instead, so that a vmapped sweep carries on.
    - `forgetting_mode`: what ``lam < 1`` forgets (when to use which:
      [identification from states](../guides/identification.md)):

        - ``"exponential"`` (default): eq. (7)-(8) exactly,
          ``R_k = lam R_{k-1} + psi_k psi_k^T``; ``theta_N`` is the exponentially
          weighted least-squares solution with the prior weighted by ``lam^N``.
          For data that excite every direction; otherwise ``P`` winds up as
          ``lam^-k`` along the others, until the run fails (reported, see `throw`).
        - ``"directional"``: only the information along the current ``psi_k`` is
          forgotten (Kulhavý; Cao and Schwartz 2000), so ``P`` stays bounded under
          poor excitation, with no bias along the excited directions. Sample by
          sample (a `lax.scan`), so slower than the other two for long data.
        - ``"regularised"``: the forgotten information is replaced by the prior's,
          ``R_k = lam R_{k-1} + psi_k psi_k^T + (1 - lam) P0^-1``: ``P <= P0``
          always, but the estimate is biased toward `theta0` (about 1 % for
          ``P0 = I``, ``lam = 0.99``).

    **Returns:** an `RLSResult` with `.theta` `(p, q)`, `.P` `(p, p)` and
    `.theta_at` for the checkpoints.

    **Raises:** `ValueError` at trace time for mismatched lengths or shapes, empty
    data (``N = 0``, ``p = 0`` or ``q = 0``), a forgetting factor outside (0, 1], an
    unknown `forgetting_mode`, a non-positive scalar `p0` or bad checkpoints, and
    (for concrete arrays, also ones closed over by a jitted function) non-finite
    data, naming the first bad sample; under `jit` the value checks run through
    `eqx.error_if`, attached to every returned array (`theta`, `P`, `theta_at`,
    `ok`), so that none of them is returned unchecked.

    **Batches.** `jax.vmap(rls)` runs many datasets at once. For very large batches
    on CPU, `lax.map(..., batch_size=16)` over the datasets is faster still: it keeps
    each chunk's data in cache between the two products that read it
    (`benchmarks/rls.py` measures both).

    **Example:**

    ```python
    import jax
    import jaxcmsd as jc

    psi = jax.random.normal(jax.random.key(0), (500, 3))  # regressors
    theta = jax.numpy.array([[1.0], [-2.0], [0.5]])
    result = jc.rls(psi, psi @ theta, checkpoints=(100,))
    print(result.theta[:, 0], result.theta_at[0, :, 0])  # final, and after 100 samples
    ```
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
    # Checks the concrete values and the mode.
    est = RecursiveLeastSquares(forgetting, p0, theta0, forgetting_mode)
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
    if est._per_sample() or block is None or block >= length:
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
