"""The paper's controller design as one differentiable map ``(Q, R) -> controller``:
``K_1 = dlqr(A_1, B_0, Q, R)`` (eq. (14)-(19)), then ``K_2 .. K_r`` by the corrected
eq. (20) from ``K_1``, then ``U = sat(-sum_j K_j X^[j])`` (eq. (12)).

Gradients flow from a closed-loop objective back to ``Q`` and ``R`` through the gains
of eq. (20), eq. (18) and the implicit gradient of the DARE (`jaxcmsd.solve_dare`).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Real

from . import _status as st
from ._controllers import PolynomialController, check_u_max
from ._custom_types import ScalarLike
from ._gains import all_gains_finite, kronecker_gains
from ._lqr import lqr_gain
from ._model import PolynomialModel
from ._weights import CholeskyWeights, DiagonalWeights, weight_is_bad


class LQRDesign(eqx.Module):
    """The design rule of the paper, on an identified model.

    **Fields:**

    - `model`: the [`jaxcmsd.PolynomialModel`][] the gains are computed on.
    - `degree`: ``r``, the highest power of the feedback: `1` is the DLQR law of
      eq. (15), `2` the paper's ``K_1 + K_2`` (eq. (23)). Static.
    - `u_max`: input saturation of the controller (`None`, a scalar or `(m,)`).

    Call it with `Q` `(n, n)` and `R` `(m, m)` (or use `from_weights`) to get a
    [`jaxcmsd.PolynomialController`][]; the call is differentiable in `Q` and `R`
    (what [`jaxcmsd.tune_qr`][] uses).

    **Raises:** `ValueError` for a `model` that is not a `PolynomialModel`, a
    `degree` that is not an integer `>= 1`, or a `u_max` of the wrong shape or not
    positive.

    **Example:**

    ```python
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.paper import table3_matrices

    A1, A2, B0 = table3_matrices()  # the paper's identified model, Table III
    model = jc.PolynomialModel(A=(A1, A2), B=(B0,))
    design = jc.LQRDesign(model, degree=2, u_max=5.0)
    controller = design(jnp.eye(4), 0.01 * jnp.eye(2))  # K1 (DLQR) + K2 (eq. (20))
    print(controller(jnp.array([0.5, 0.0, -0.5, 0.0])))
    ```
    """

    model: PolynomialModel
    degree: int = eqx.field(static=True)
    u_max: Real[Array, ""] | Real[Array, " m"] | None

    def __init__(
        self,
        model: PolynomialModel,
        degree: int = 1,
        u_max: ScalarLike | Real[ArrayLike, " m"] | None = None,
    ):
        if not isinstance(model, PolynomialModel):
            raise ValueError(f"model must be a PolynomialModel, got {type(model)}")
        if not isinstance(degree, int) or degree < 1:
            raise ValueError(f"degree must be an integer >= 1, got {degree!r}")
        self.model = model
        self.degree = degree
        self.u_max = check_u_max(u_max, model.m)

    def gains(
        self, Q: Real[ArrayLike, "n n"], R: Real[ArrayLike, "m m"]
    ) -> tuple[tuple[Float[Array, "m _"], ...], Bool[Array, ""]]:
        """``((K_1, ..., K_r), ok)``: the gains (``K_j`` of shape `(m, n^j)`) for
        weights `Q` `(n, n)` and `R` `(m, m)`, and whether the design succeeded:
        the weights are finite, `Q` positive semi-definite and `R` positive
        definite, the DARE was solved and every gain is finite (where
        it did not, every gain is zero; nothing raises, so a tuning run or a sweep
        over weights can flag it)."""
        return _design_gains(self, Q, R)

    def __call__(
        self, Q: Real[ArrayLike, "n n"], R: Real[ArrayLike, "m m"]
    ) -> PolynomialController:
        """The controller ``U = sat(-sum_j K_j X^[j])`` for `Q` `(n, n)`, `R`
        `(m, m)`; where the DARE has no solution its `status` is `DESIGN_FAILED`
        (its gains are zero placeholders and rollouts with it report that status)."""
        return self._controller(*self.gains(Q, R))

    def from_weights(
        self, weights: DiagonalWeights | CholeskyWeights
    ) -> tuple[PolynomialController, Bool[Array, ""]]:
        """`(controller, ok)` for parametrised weights."""
        gains, ok = self.gains(*weights.matrices())
        return self._controller(gains, ok), ok

    def _controller(self, gains, ok) -> PolynomialController:
        # A failed design's gains are zero placeholders: the controller carries the
        # failure as its status, so that every rollout with it reports DESIGN_FAILED
        # (and objectives count it as failed) instead of running a zero controller.
        status = jnp.where(ok, st.SUCCESS, st.DESIGN_FAILED)
        return PolynomialController(gains, self.u_max, status)


@eqx.filter_jit  # eager calls compile once per design structure
def _design_gains(design: LQRDesign, Q, R):
    a1, b0 = design.model.A[0], design.model.B[0]
    dtype = b0.dtype
    q, r = jnp.asarray(Q, dtype), jnp.asarray(R, dtype)
    # Non-finite weights (e.g. exp overflow in float32) fail the design; the DARE
    # then sees benign inputs, so no 0 * inf reaches the gradient.
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(r))
    # An LQR design needs a cost that is never negative: Q positive semi-definite
    # and R positive definite (the DARE alone can have a stabilising solution for an
    # indefinite Q, e.g. Q = -I with A = 0, which is no LQR design).
    weights_ok = ~weight_is_bad(q) & ~weight_is_bad(r, definite=True)
    q = jnp.where(finite, q, jnp.eye(q.shape[-1], dtype=dtype))
    r = jnp.where(finite, r, jnp.eye(r.shape[-1], dtype=dtype))
    k1, ok = lqr_gain(a1, b0, q, r, throw=False, return_status=True)
    gains = kronecker_gains(design.model, k1, design.degree, throw=False)
    # Non-finite higher gains (a model whose higher coefficients are not finite)
    # fail the design too: no NaN gain is handed on as a success.
    ok = ok & finite & weights_ok & all_gains_finite(gains)
    return tuple(jnp.where(ok, k, 0) for k in gains), ok
