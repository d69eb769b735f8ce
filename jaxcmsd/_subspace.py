"""Linear subspace identification from input-output records (N4SID).

The model is the innovation form

    x_{k+1} = A x_k + B u_k + K e_k,     y_k = C x_k + D u_k + e_k,

identified from one record ``(u_k, y_k)``, ``k = 0..N-1``, by the steps of Van
Overschee and De Moor's N4SID (Automatica 30 (1994) 75-93) in the form of
Verhaegen and Verdult's *Filtering and System Identification* (2007, sec. 9.6):

1. Block Hankel matrices of ``s`` block rows (`block_rows`): the past inputs and
   outputs ``W_p = [U_p; Y_p]`` and the future ``U_f``, ``Y_f``.
2. The LQ factorisation of ``[U_f; W_p; Y_f]`` (a QR of its transpose) and from it
   the oblique projection of the future outputs along the future inputs onto the
   past, ``O = L_32 L_22^+ W_p``: the extended observability matrix times the state
   sequence, ``O = Gamma_s X``, exactly so for noise-free data.
3. The SVD ``O = U S V^T``: the singular values say the order; the states are
   ``X = S_n^(1/2) V_n^T`` (a balanced basis: the first `order` of them).
4. ``A, B, C, D`` by least squares on ``[x_{k+1}; y_k] = [A B; C D] [x_k; u_k]``,
   and the covariances of its residuals ``Q = cov(w)``, ``R = cov(v)``,
   ``S = cov(w, v)``; with `kalman=True` the steady-state Kalman gain of the
   predictor from them, through the DARE (`jaxcmsd.solve_dare` on the dual).

The states are estimated for every window of the record (not only the LQ's
columns) and the regression runs over ``k = s .. N-2``, as `nfoursid` does, so
that the two agree to rounding on the same data (the tests compare them). The SVD
and QR are LAPACK's (``jnp.linalg``): `n4sid` is meant to be called once per
record (it jits), not vmapped on CPU, and is not meant to be differentiated (the
SVD's gradient is undefined where singular values meet).

It lives beside the estimation layer because its Kalman gain needs the DARE.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from ._dare import solve_dare
from ._data import IODataset
from ._linalg import solve

__all__ = ["LinearStateSpace", "n4sid"]


class LinearStateSpace(eqx.Module):
    """A linear discrete-time state-space model in innovation form, as `n4sid`
    returns it:

        x_{k+1} = A x_k + B u_k + K e_k,     y_k = C x_k + D u_k + e_k.

    **Fields:** `A` `(n, n)`, `B` `(n, m)`, `C` `(p, n)`, `D` `(p, m)`; `K` `(n, p)`,
    the Kalman gain of the predictor (zeros unless `n4sid(kalman=True)`); `Q`
    `(n, n)`, `R` `(p, p)`, `S` `(n, p)`: the covariances of the process and
    measurement residuals of the fit; `singular_values` `(p s,)`: those of the
    oblique projection, descending, that the order is read from; `dt`, the sample
    time.
    """

    A: Float[Array, "n n"]
    B: Float[Array, "n m"]
    C: Float[Array, "p n"]
    D: Float[Array, "p m"]
    K: Float[Array, "n p"]
    Q: Float[Array, "n n"]
    R: Float[Array, "p p"]
    S: Float[Array, "n p"]
    singular_values: Float[Array, " ps"]
    dt: Float[Array, ""]

    @property
    def order(self) -> int:
        """``n``, the number of states."""
        return self.A.shape[0]

    def markov_parameters(self, count: int) -> Float[Array, "count p m"]:
        """The impulse response ``D, CB, CAB, ..., C A^(count-2) B``, `(count, p, m)`
        (invariant under a change of the state's basis)."""

        def step(a_power, _):
            return self.A @ a_power, self.C @ a_power @ self.B

        _, rest = jax.lax.scan(
            step, jnp.eye(self.order, dtype=self.A.dtype), None, length=count - 1
        )
        return jnp.concatenate([self.D[None], rest])

    def simulate(
        self,
        inputs: Real[ArrayLike, "N m"],
        x0: Real[ArrayLike, " n"] | None = None,
    ) -> Float[Array, "N p"]:
        """The free-run outputs ``y_k = C x_k + D u_k`` for the inputs `(N, m)`,
        from `x0` `(n,)` (default zeros), without the innovations."""
        u = jnp.asarray(inputs, self.A.dtype)
        x = jnp.zeros(self.order, self.A.dtype) if x0 is None else jnp.asarray(x0)

        def step(x, u_k):
            return self.A @ x + self.B @ u_k, self.C @ x + self.D @ u_k

        return jax.lax.scan(step, x.astype(self.A.dtype), u)[1]


def _hankel(x, rows: int, cols: int):
    """The block Hankel matrix `(rows * d, cols)` of the samples `x` `(N, d)`:
    column ``j`` stacks ``x_j, ..., x_{j+rows-1}``."""
    return jnp.concatenate([x[i : i + cols].T for i in range(rows)], axis=0)


def _check(data, order, block_rows):
    if not isinstance(data, IODataset):
        raise ValueError(f"data must be a jaxcmsd.IODataset, got {type(data).__name__}")
    for name, value in (("order", order), ("block_rows", block_rows)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ValueError(f"{name} must be an int, got {value!r}")
    n_samples, p = data.outputs.shape
    m = data.inputs.shape[1]
    s = int(block_rows)
    if s < 2:
        raise ValueError(f"block_rows must be >= 2, got {s}")
    if not 1 <= order <= p * s - 1:
        raise ValueError(
            f"order must be in 1..{p * s - 1} (outputs {p} x block_rows {s}, less "
            f"one), got {order}"
        )
    need = 2 * s + 2 * (m + p) * s - 1
    if n_samples < need:
        raise ValueError(
            f"the record is too short for block_rows={s}: it has {n_samples} "
            f"samples, and {need} are needed (2 s + 2 (m + p) s - 1 with m={m} "
            f"inputs, p={p} outputs)"
        )


def n4sid(
    data: IODataset,
    order: int,
    *,
    block_rows: int = 10,
    kalman: bool = False,
) -> LinearStateSpace:
    """Identify a linear state-space model of `order` states from an input-output
    record by N4SID subspace identification (the steps: `jaxcmsd._subspace`).

    ```python
    import jax
    import numpy as np
    import jaxcmsd as jc

    A = np.array([[0.9, 0.2], [-0.2, 0.9]])
    B, C = np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])
    u = np.asarray(jax.random.normal(jax.random.key(0), (400, 1)))
    x, y = np.zeros(2), []
    for u_k in u:
        y.append(C @ x)
        x = A @ x + B @ u_k
    model = jc.n4sid(jc.IODataset(np.array(y), u, 0.1), order=2)
    print(model.singular_values[:3])  # two large, then rounding: order 2
    print(model.markov_parameters(4)[:, 0, 0])  # 0, CB, CAB, CA^2B
    ```

    **Arguments:**

    - `data`: an [`jaxcmsd.IODataset`][], outputs `(N, p)` and inputs `(N, m)`
      sampled together (``y_k``, ``u_k``); its dtype is kept.
    - `order`: the number of states ``n``, ``1 <= n < p s``. Read it from the
      `singular_values` of a first call (a gap after the ``n``-th).
    - `block_rows`: ``s``, the block rows of the Hankel matrices, ``>= 2`` and
      larger than the order (default 10): larger captures slower dynamics and
      costs more. The input must excite every frequency the Hankel matrices see
      (persistently exciting of order ``2 s``): white or binary noise does; a
      multisine of fewer than ``s`` tones does not, and the estimate then
      amplifies the noise.
    - `kalman`: also compute the steady-state Kalman gain `K` of the predictor
      from the residuals' covariances (a DARE; it fails, with an error, when the
      data are noise-free and the covariances singular).

    **Returns:** a [`jaxcmsd.LinearStateSpace`][] with `A`, `B`, `C`, `D`, `K`, the
    residuals' covariances and the `singular_values` `(p s,)`.

    **Raises:** `ValueError` for data that are not an `IODataset`, an `order` or
    `block_rows` that is not an int in range, or a record too short for
    `block_rows` (it needs ``2 s + 2 (m + p) s - 1`` samples).
    """
    _check(data, order, block_rows)
    dtype = data.outputs.dtype
    A, B, C, D, Q, R, S, sv = _n4sid(
        data.outputs, data.inputs.astype(dtype), int(order), int(block_rows)
    )
    n, p = A.shape[0], C.shape[0]
    K = jnp.zeros((n, p), dtype)
    if kalman:
        P = solve_dare(A.T, C.T, Q, R, S)
        K = solve((C @ P @ C.T + R).T, (A @ P @ C.T + S).T).T
    return LinearStateSpace(A, B, C, D, K, Q, R, S, sv, jnp.asarray(data.dt, dtype))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _n4sid(y, u, order: int, s: int):
    n_samples, p = y.shape
    m = u.shape[1]
    j = n_samples - 2 * s + 1  # the LQ's columns
    u_hank, y_hank = _hankel(u, 2 * s, j), _hankel(y, 2 * s, j)
    u_past, u_future = u_hank[: m * s], u_hank[m * s :]
    y_past, y_future = y_hank[: p * s], y_hank[p * s :]
    stacked = jnp.concatenate([u_future, u_past, y_past, y_future])
    lower = jnp.linalg.qr(stacked.T, mode="r").T  # L of [U_f; W_p; Y_f] = L Q^T
    mu, w = m * s, (m + p) * s
    l22 = lower[mu : mu + w, mu : mu + w]
    l32 = lower[mu + w :, mu : mu + w]
    # The past of every window of the record: the states at k = s .. N (the last
    # one, after the record's last input, is not used).
    cols = n_samples - s + 1
    past = jnp.concatenate([_hankel(u, s, cols), _hankel(y, s, cols)])
    projection = l32 @ jnp.linalg.pinv(l22) @ past  # Gamma_s X, (p s, cols)
    _, sv, vt = jnp.linalg.svd(projection, full_matrices=False)
    x = (jnp.sqrt(sv[:order])[:, None] * vt[:order])[:, :-1]  # k = s .. N-1
    # [x_{k+1}; y_k] = [A B; C D] [x_k; u_k] over k = s .. N-2.
    regressors = jnp.concatenate([x[:, :-1], u[s:-1].T])
    targets = jnp.concatenate([x[:, 1:], y[s:-1].T])
    theta = jnp.linalg.lstsq(regressors.T, targets.T)[0].T
    residuals = targets - theta @ regressors
    cov = residuals @ residuals.T / residuals.shape[1]
    cov = (cov + cov.T) / 2
    A, B = theta[:order, :order], theta[:order, order:]
    C, D = theta[order:, :order], theta[order:, order:]
    Q, R, S = cov[:order, :order], cov[order:, order:], cov[:order, order:]
    return A, B, C, D, Q, R, S, sv
