"""The NARX model, a structure and its coefficient matrix: one-step prediction, the
free-run simulation (one `lax.scan`) and the companion (lagged state-space) form.

A NARX model is also a state-space model in lagged (companion) form, with state
``X_k = [1, y[k-1..k-na], u[k-1..k-nb]]`` and input ``u[k]``:
`NARXModel.to_polynomial_model` writes it as a `jaxcmsd.PolynomialModel`, exactly
(when no term is nonlinear in ``u[k]``), so that what applies to polynomial models
(``simulate``, the Kronecker gains, saving) applies to it too.
"""

import collections
import itertools
import math
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Real

from .. import _status as st
from .._custom_types import (
    IntScalar,
    ScalarLike,
    all_finite,
    check_fits,
    escape_radius_checked,
    is_concrete,
)
from .._data import IODataset
from .._model import PolynomialModel
from .structure import (
    _BEYOND_BYTES,
    NARXStructure,
    _channel_names,
    _integer,
    _lag_stack,
    _term_words,
)


class NARXModel(eqx.Module):
    """A polynomial NARX model: a `NARXStructure` and its coefficients.

    **Fields:** `structure` (static); `theta`, shape `(n_terms, n_outputs)`:
    ``y[k] = theta^T phi(z_k)``. A leaf, so the model is differentiable in it (what
    `jaxcmsd.refine_free_run` uses) and a batch of models can be vmapped.

    **Raises:** `ValueError` for a `theta` of the wrong shape, or one given as a
    concrete array that is not finite.
    """

    structure: NARXStructure
    theta: Float[Array, "*batch n_terms n_outputs"]

    def __init__(
        self, structure: NARXStructure, theta: Real[ArrayLike, "n_terms n_outputs"]
    ):
        if not isinstance(structure, NARXStructure):
            raise ValueError(
                f"structure must be a NARXStructure, got {type(structure).__name__}"
            )
        raw = theta
        theta = jnp.asarray(theta)
        theta = theta.astype(jnp.result_type(float, theta))
        want = (structure.n_terms, structure.n_outputs)
        if theta.shape != want:
            raise ValueError(f"theta must have shape {want}, got {theta.shape}")
        if is_concrete(raw):
            theta = all_finite(theta, "NARXModel: theta")
        self.structure, self.theta = structure, theta

    def unstandardise(
        self,
        output_mean: ScalarLike | Real[ArrayLike, " n_outputs"],
        output_std: ScalarLike | Real[ArrayLike, " n_outputs"],
        input_mean: ScalarLike | Real[ArrayLike, " n_inputs"],
        input_std: ScalarLike | Real[ArrayLike, " n_inputs"],
    ) -> "NARXModel":
        """The same model on the raw signals, for a model fitted on standardised ones,
        ``(y - output_mean) / output_std`` and ``(u - input_mean) / input_std`` (per
        channel): each term's product of ``(z - mean) / std`` is expanded, so the
        result holds every monomial the expansion produces (more terms than this
        model, and a constant), with exactly the same free run in raw units.

        **Arguments:** the means and standard deviations, scalars or one per output
        (`n_outputs`) and per input (`n_inputs`) channel; standard deviations > 0.

        **Returns:** a `NARXModel` on the raw signals.
        """
        s = self.structure
        stats = []
        for name, value, count in (
            ("output_mean", output_mean, s.n_outputs),
            ("output_std", output_std, s.n_outputs),
            ("input_mean", input_mean, s.n_inputs),
            ("input_std", input_std, s.n_inputs),
        ):
            v = np.broadcast_to(np.asarray(value, np.float64), (count,)).copy()
            if not np.all(np.isfinite(v)) or (name.endswith("std") and np.any(v <= 0)):
                raise ValueError(
                    f"unstandardise: {name} must be finite"
                    + (" and > 0" if name.endswith("std") else "")
                    + f", got {value!r}"
                )
            stats.append(v)
        y_mu, y_sd, u_mu, u_sd = stats
        first = 0 if s.current_input else 1
        mu = [y_mu[c] for c in range(s.n_outputs) for _ in range(s.output_lags)]
        mu += [
            u_mu[c] for c in range(s.n_inputs) for _ in range(first, s.input_lags + 1)
        ]
        sd = [y_sd[c] for c in range(s.n_outputs) for _ in range(s.output_lags)]
        sd += [
            u_sd[c] for c in range(s.n_inputs) for _ in range(first, s.input_lags + 1)
        ]
        theta = np.asarray(self.theta, np.float64)
        # Each term t = prod_v z_v^m_v becomes prod_v (z_v / sd_v - mu_v / sd_v)^m_v,
        # expanded by the binomial theorem: prod_v (m_v + 1) terms (not 2^deg t).
        powers = [list(collections.Counter(t).items()) for t in s.terms]
        expanded, bound = 0, "up to"
        for p in powers:
            expanded += math.prod(m + 1 for _, m in p)
            if expanded * 8 > _BEYOND_BYTES:
                bound = "more than"
                break
        words = _term_words(s.degree)
        check_fits(
            f"unstandardise: {bound} {expanded:,} terms of degree up to {s.degree:,} "
            f"(a table of about {words:,} words a term)",
            (expanded, words),
            np.int64,
        )
        coeffs: dict = {}
        for j, p in enumerate(powers):
            for ks in itertools.product(*(range(m + 1) for _, m in p)):
                term = tuple(v for (v, _), k in zip(p, ks) for _ in range(k))
                factor = math.prod(
                    math.comb(m, k) * sd[v] ** -k * (-mu[v] / sd[v]) ** (m - k)
                    for (v, m), k in zip(p, ks)
                )
                coeffs[term] = coeffs.get(term, 0.0) + factor * theta[j]
        coeffs = {t: c * y_sd for t, c in coeffs.items()}
        coeffs[()] = coeffs.get((), 0.0) + y_mu
        terms = sorted(coeffs, key=lambda t: (len(t), t))
        raw = NARXStructure(
            s.n_outputs, s.n_inputs, s.output_lags, s.input_lags, s.current_input, terms
        )
        return NARXModel(
            raw, jnp.asarray(np.stack([coeffs[t] for t in terms]), self.theta.dtype)
        )

    def equations(
        self,
        output_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        *,
        precision: int = 6,
    ) -> str:
        """The identified model as text, one equation per output, every term in the
        structure's order: ``y[k] = 1.93 y[k-1] - 0.95 y[k-2] + ...``."""
        s = self.structure
        names = s.term_names(output_names, input_names)
        outs = _channel_names(output_names, s.n_outputs, "y")
        theta = np.asarray(self.theta)
        lines = []
        for j, y in enumerate(outs):
            parts = []
            for c, name in zip(theta[:, j], names):
                mag = f"{abs(c):.{precision}g}"
                body = mag if name == "1" else f"{mag} {name}"
                sign = "-" if c < 0 else "+"
                parts.append(f"{sign} {body}" if parts or c < 0 else body)
            lines.append(f"{y}[k] = " + " ".join(parts))
        return "\n".join(lines)

    def predict(self, data: IODataset) -> Float[Array, "M n_outputs"]:
        """One-step-ahead prediction of ``y[k]``, ``k = max_lag .. N-1``, from the
        measured outputs and inputs; shape `(N - max_lag, n_outputs)`."""
        phi, _ = self.structure.regressors(data)
        return phi @ self.theta.astype(phi.dtype)

    def simulate(
        self,
        inputs: Real[ArrayLike, "N n_inputs"],
        initial_outputs: Real[ArrayLike, "N0 n_outputs"],
        *,
        escape_radius: ScalarLike = st.ESCAPE_RADIUS,
        return_status: bool = False,
    ) -> Float[Array, "N n_outputs"] | tuple[Float[Array, "N n_outputs"], IntScalar]:
        """Free-run simulation: the outputs from the inputs alone, started from the
        given first outputs (`lax.scan`; differentiable in `theta`).

        **Arguments:**

        - `inputs`: shape `(N, n_inputs)`, the whole record.
        - `initial_outputs`: the first ``N0`` measured outputs, shape
          `(N0, n_outputs)`, ``max_lag <= N0 < N``; the simulation predicts
          ``y[N0..N-1]``. (The first ``N0`` inputs are read as its lagged inputs.)
        - `escape_radius`: a run with ``max |y| > escape_radius`` has diverged; a
          scalar ``> 0`` (`inf`: no escape check, only the non-finite one).
        - `return_status`: if `True` return `(outputs, status)`, with the outputs
          held at the last good value after a failure (`ESCAPED` or `NONFINITE`);
          if `False` raise on failure.

        **Returns:** shape `(N, n_outputs)`: the `initial_outputs`, then the
        simulated ones (and the status).

        **Raises:** `ValueError` for shapes that do not fit, an `escape_radius` that
        is NaN, ``<= 0`` or not a scalar (under `jit`, a traced one: an
        `eqx.error_if` on the outputs), or lagged inputs beyond memory.
        """
        s = self.structure
        inputs = jnp.asarray(inputs)
        y0 = jnp.asarray(initial_outputs)
        if (
            inputs.ndim != 2
            or inputs.shape[1] != s.n_inputs
            or y0.ndim != 2
            or y0.shape[1] != s.n_outputs
        ):
            raise ValueError(
                f"simulate needs inputs (N, {s.n_inputs}) and initial_outputs "
                f"(N0, {s.n_outputs}); got {inputs.shape} and {y0.shape}"
            )
        if not s.max_lag <= y0.shape[0] < inputs.shape[0] or y0.shape[0] == 0:
            raise ValueError(
                f"simulate needs max(max_lag, 1) = {max(s.max_lag, 1)} <= N0 < N "
                f"initial outputs; got N0 = {y0.shape[0]} for N = {inputs.shape[0]}"
            )
        escape_radius = escape_radius_checked(escape_radius, "NARXModel.simulate")
        dtype = jnp.result_type(self.theta, inputs, y0, float)
        rows = inputs.shape[0] - y0.shape[0]
        columns = s.n_inputs * (s.input_lags + s.current_input)
        check_fits(
            f"NARXModel.simulate: the {columns:,} lagged inputs of {rows:,} samples",
            (rows, columns),
            dtype,
        )
        outputs, code, _ = _simulate(
            self, inputs.astype(dtype), y0.astype(dtype), escape_radius
        )
        if return_status:
            return outputs, code
        return st.raise_on_failure(outputs, code, "NARXModel.simulate")

    def free_run(
        self, data: IODataset, init: int | None = None, **kwargs: Any
    ) -> Float[Array, "N n_outputs"] | tuple[Float[Array, "N n_outputs"], IntScalar]:
        """`simulate` on a dataset's inputs from its first `init` measured outputs
        (default `max_lag`, at least 1); keyword arguments go to `simulate`."""
        init = max(self.structure.max_lag, 1) if init is None else int(init)
        return self.simulate(data.inputs, data.outputs[:init], **kwargs)

    # --- companion form --------------------------------------------------------------

    def to_polynomial_model(self) -> PolynomialModel:
        """The model in lagged-state (companion) form, as a `PolynomialModel` with
        state ``X_k = [1, y[k-1..k-na], u[k-1..k-nb]]`` (channel-major; the leading
        1 only if a term is constant) and input ``u[k]``; `companion_state` builds
        ``X_k`` from data. Exact: its free run equals `simulate`'s.

        **Raises:** `ValueError` if a term is nonlinear in ``u[k]`` (eq. (1) is
        affine in the input), naming the term.
        """
        s = self.structure
        if s.output_lags < 1:
            raise ValueError(
                "to_polynomial_model needs output_lags >= 1: the outputs are the "
                "companion form's states (with output_lags = 0 the model is a static "
                "map of the inputs)"
            )
        n_y, n_u = s.n_outputs * s.output_lags, s.n_inputs * s.input_lags
        has_one = any(not t for t in s.terms)
        off = int(has_one)
        n = off + n_y + n_u
        m = s.n_inputs
        # Where each regressor variable lives: ("x", state index) or ("u", input).
        where = [("x", off + i) for i in range(n_y)]
        for c in range(s.n_inputs):
            if s.current_input:
                where.append(("u", c))
            where += [
                ("x", off + n_y + c * s.input_lags + i) for i in range(s.input_lags)
            ]
        names = s.term_names()
        theta = self.theta
        dtype = theta.dtype
        degree = max(s.degree, 1)
        # sum_i n n^i (A_1..A_d) + sum_i n m n^i (B_0..B_{d-1}), stopped once past
        # any memory.
        entries = 0
        for i in range(degree):
            entries += n * n ** (i + 1) + n * m * n**i
            if entries * 8 > _BEYOND_BYTES:
                break
        check_fits(
            f"to_polynomial_model: the companion form's A_1..A_{degree}, "
            f"B_0..B_{degree - 1} for n = {n} states and degree {degree}",
            (entries,),
            dtype,
        )
        A = [jnp.zeros((n, n**i), dtype) for i in range(1, degree + 1)]
        B = [jnp.zeros((n, m * n**i), dtype) for i in range(degree)]
        for j, t in enumerate(s.terms):
            xs = tuple(sorted(where[v][1] for v in t if where[v][0] == "x"))
            us = [where[v][1] for v in t if where[v][0] == "u"]
            if len(us) > 1:
                raise ValueError(
                    f"to_polynomial_model: term {names[j]!r} is nonlinear in the "
                    "current input, which a PolynomialModel (affine in u[k]) cannot "
                    "represent"
                )
            if not xs and not us:  # the constant: the 1 state, A_1
                xs = (0,)
            d = len(xs)
            rows = [off + c * s.output_lags for c in range(s.n_outputs)]
            if us:
                col = us[0] * n**d + _kron_column(xs, n)
                B[d] = B[d].at[jnp.asarray(rows), col].set(theta[j])
            else:
                A[d - 1] = (
                    A[d - 1].at[jnp.asarray(rows), _kron_column(xs, n)].set(theta[j])
                )
        # The shifts: y[k-i] -> y[k-i-1] and u[k-i] -> u[k-i-1]; u[k] enters by B_0.
        shift = np.zeros((n, n))
        if has_one:
            shift[0, 0] = 1.0
        for c in range(s.n_outputs):
            base = off + c * s.output_lags
            for i in range(1, s.output_lags):
                shift[base + i, base + i - 1] = 1.0
        b0 = np.zeros((n, m))
        for c in range(s.n_inputs):
            base = off + n_y + c * s.input_lags
            if s.input_lags:
                b0[base, c] = 1.0
            for i in range(1, s.input_lags):
                shift[base + i, base + i - 1] = 1.0
        A[0] = A[0] + jnp.asarray(shift, dtype)
        B[0] = B[0] + jnp.asarray(b0, dtype)
        return PolynomialModel(tuple(A), tuple(B))

    def companion_state(
        self,
        outputs: Real[ArrayLike, "No n_outputs"],
        inputs: Real[ArrayLike, "Ni n_inputs"],
        k: int,
    ) -> Float[Array, " n"]:
        """The companion state ``X_k`` of `to_polynomial_model` from measured data
        (``y[k-na..k-1]`` and ``u[k-nb..k-1]``); needs ``max_lag <= k``."""
        s = self.structure
        outputs, inputs = s._check_channels(
            outputs, inputs, "companion_state", same_length=False
        )
        k = _integer(k, "companion_state: k", 0)
        if not s.max_lag <= k <= min(outputs.shape[0], inputs.shape[0]):
            raise ValueError(
                f"companion_state needs max_lag = {s.max_lag} <= k <= N, got k = {k}"
            )
        dtype = self.theta.dtype
        parts = []
        if any(not t for t in s.terms):
            parts.append(jnp.ones((1,), dtype))
        parts += [
            outputs[k - i, c][None]
            for c in range(s.n_outputs)
            for i in range(1, s.output_lags + 1)
        ]
        parts += [
            inputs[k - i, c][None]
            for c in range(s.n_inputs)
            for i in range(1, s.input_lags + 1)
        ]
        return jnp.concatenate([p.astype(dtype) for p in parts])


def _kron_column(xs, n):
    """The first column of ``X^[d]`` holding the monomial of sorted indices `xs`."""
    col = 0
    for v in xs:
        col = col * n + v
    return col


@eqx.filter_jit
def _simulate(model: NARXModel, inputs, y0, escape_radius):
    s = model.structure
    n0 = y0.shape[0]
    first = 0 if s.current_input else 1
    # The input part of z_k for k = n0 .. N-1, computed up front (it is known).
    u_part = _lag_stack(inputs, s.input_lags, first, n0)
    theta = model.theta.astype(inputs.dtype)
    # The output window, newest first per channel: window[c, i] = y_c[k-1-i].
    window = (
        jnp.flip(y0[n0 - s.output_lags :], axis=0).T
        if s.output_lags
        else (jnp.zeros((s.n_outputs, 0), inputs.dtype))
    )

    def body(carry, up):
        win, code, last = carry
        # As `_status.held_step`: a failed run steps zeros and keeps its last good
        # window, output and status.
        code = jnp.where(
            (code == st.SUCCESS) & ~jnp.all(jnp.isfinite(up)), st.NONFINITE, code
        )
        alive = code == st.SUCCESS
        z = jnp.concatenate(
            [jnp.where(alive, win, 0).reshape(-1), jnp.where(alive, up, 0)]
        )
        y = s.phi(z) @ theta
        code = jnp.where(alive, st.bounded_status(y, escape_radius), code)
        code = code.astype(jnp.int32)
        ok = code == st.SUCCESS
        y = jnp.where(ok, y, last)
        if s.output_lags:
            win = jnp.where(ok, jnp.concatenate([y[:, None], win[:, :-1]], 1), win)
        return (win, code, y), (y, ok)

    init = (window, jnp.asarray(st.SUCCESS, jnp.int32), y0[-1])
    (_, code, _), (ys, oks) = lax.scan(body, init, u_part)
    # `oks[j]`: whether step j (sample n0 + j) was taken (else held); the
    # sensitivity recursion of `jaxcmsd._narx.refine` reads it.
    return jnp.concatenate([y0, ys]), code, oks
