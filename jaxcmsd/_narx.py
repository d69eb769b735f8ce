"""Input-output polynomial models (NARX): a structure of lagged outputs and inputs and
the monomials of them up to a degree, and the model that it and a coefficient matrix
make.

The output of sample k is predicted from the *regressor variables*

    z_k = [y_1[k-1], ..., y_1[k-na], y_2[k-1], ..., u_1[k], ..., u_1[k-nb], ...]

(``u[k]`` only with `current_input=True`), by the polynomial

    y[k] = theta^T phi(z_k),    phi(z) = the monomials of z of degree 0..d,

one coefficient column per output (all outputs share the regressor, as the state
equations of `jaxcmsd.Structure` do, so one least-squares or RLS covariance serves
all of them). A *term* is a monomial, stored as the sorted tuple of its variables'
indices in ``z`` (``()`` is the constant): terms nonlinear in the input are allowed.

A NARX model is also a state-space model in lagged (companion) form, with state
``X_k = [1, y[k-1..k-na], u[k-1..k-nb]]`` and input ``u[k]``:
`NARXModel.to_polynomial_model` writes it as a `jaxcmsd.PolynomialModel`, exactly
(when no term is nonlinear in ``u[k]``), so that what applies to polynomial models
(``simulate``, the Kronecker gains, saving) applies to it too.
"""

import collections
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _status as st
from ._custom_types import (
    all_finite,
    check_fits,
    count_text,
    escape_radius_checked,
    is_concrete,
)
from ._data import IODataset
from ._model import PolynomialModel


def _term_words(degree: int) -> int:
    """About how many machine words (an upper bound) a term of degree up to `degree`
    takes at the peak of building a structure: its tuple (a header and one pointer
    per index), its slot in the table, and the transient lists that the checks make
    over the indices (equinox's check of a static field among them)."""
    return 16 + 4 * degree


#: More bytes than any machine has (a zebibyte): a count past it is not finished.
_BEYOND_BYTES = 2**70


def _integer(value, name, minimum=None):
    """`value` as an int, refusing bools, non-integers (2.5) and values below
    `minimum`, naming it."""
    try:
        ok = not isinstance(value, bool) and int(value) == value
    except (TypeError, ValueError):
        ok = False
    if not ok or (minimum is not None and int(value) < minimum):
        bound = "" if minimum is None else f" >= {minimum}"
        raise ValueError(f"{name} must be an integer{bound}, got {value!r}")
    return int(value)


def _comb_within(n: int, k: int, stop: int) -> int | None:
    """``C(n, k)`` exactly where that is cheap or it is at most about `stop`, else
    None (certainly more than `stop`): a binomial of huge arguments is estimated
    (``lgamma``), never computed."""
    if k < 0 or k > n:
        return 0
    k = min(k, n - k)
    if k == 0:
        return 1
    if k <= 64 and n.bit_length() <= 256:  # a few products of small ints
        return math.comb(n, k)
    if n > max(stop, 2**60):  # C(n, k) >= n for 0 < k < n (and lgamma overflows)
        return None
    log = math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)
    if log > math.log(max(stop, 1)) + 1:
        return None
    return math.comb(n, k)


def _monomials(n_variables: int, degree: int, stop: int) -> int | None:
    """The monomials of degree exactly `degree` in `n_variables` variables,
    ``C(n + d - 1, d)`` (None: more than `stop`)."""
    if degree < 0:
        return 0
    if n_variables == 0:
        return int(degree == 0)
    return _comb_within(n_variables + degree - 1, degree, stop)


def _monomials_between(n_variables: int, lowest: int, highest: int, stop: int):
    """The monomials of degree `lowest..highest` in `n_variables` variables:
    ``C(n + highest, highest) - C(n + lowest - 1, lowest - 1)`` (None: more than
    `stop`, give or take the few below `lowest`)."""
    lowest = max(lowest, 0)
    if highest < lowest:
        return 0
    all_up_to = _comb_within(n_variables + highest, highest, stop + 1)
    if all_up_to is None:
        return None
    below = math.comb(n_variables + lowest - 1, lowest - 1) if lowest else 0
    return all_up_to - below


def _polynomial_count(n_y: int, n_u: int, degree: int, lowest: int, cap: int, stop):
    """How many terms `NARXStructure.polynomial` enumerates: the monomials of degree
    `lowest..degree` in ``n_y + n_u`` variables with at most `cap` factors among the
    last `n_u` (exact integers, from the closed forms). With a cap the count is a
    sum over the input degree. None where it is past `stop` and would be costly to
    compute exactly (a huge count is never computed)."""
    if cap >= degree or n_u == 0:
        return _monomials_between(n_y + n_u, lowest, degree, stop)
    total = 0
    for j in range(cap + 1):
        inputs = _monomials(n_u, j, stop)
        outputs = _monomials_between(n_y, lowest - j, degree - j, stop)
        if inputs == 0 or outputs == 0:
            continue
        if inputs is None or outputs is None:
            return None
        total += inputs * outputs
        if total > stop:
            return None
    return total


def _capped_monomials(n_y: int, n_vars: int, degree: int, cap: int) -> list:
    """The monomials of degree `degree` with at most `cap` factors of index
    ``>= n_y``, in the order of `itertools.combinations_with_replacement` (built from
    their output and input parts, so that no excluded monomial is visited)."""
    terms = [
        ys + us
        for j in range(min(cap, degree) + 1)
        for ys in itertools.combinations_with_replacement(range(n_y), degree - j)
        for us in itertools.combinations_with_replacement(range(n_y, n_vars), j)
    ]
    terms.sort()
    return terms


def _check_io(data, structure, what, owner="structure"):
    """`data` an `IODataset` and `structure` a `NARXStructure` with its channel
    counts, or a `ValueError` naming `what` (and the `owner` of the structure)."""
    if not isinstance(data, IODataset):
        raise ValueError(
            f"{what}: data must be an IODataset, got {type(data).__name__}"
        )
    if not isinstance(structure, NARXStructure):
        raise ValueError(
            f"{what}: structure must be a NARXStructure, got {type(structure).__name__}"
        )
    if (
        data.outputs.shape[-1] != structure.n_outputs
        or data.inputs.shape[-1] != structure.n_inputs
    ):
        raise ValueError(
            f"{what}: the {owner} has {structure.n_outputs} outputs and "
            f"{structure.n_inputs} inputs; the data have outputs {data.outputs.shape} "
            f"and inputs {data.inputs.shape}"
        )


class NARXStructure(eqx.Module):
    """The terms of a polynomial NARX model (all fields static).

    **Fields:**

    - `n_outputs`, `n_inputs`: ``ny`` and ``nu`` (>= 1 each).
    - `output_lags`: ``na``, the past outputs ``y[k-1..k-na]`` in the regressor.
    - `input_lags`: ``nb``, the past inputs ``u[k-1..k-nb]``.
    - `current_input`: whether ``u[k]`` is a regressor variable too.
    - `terms`: the monomials, each a sorted tuple of variable indices (``()`` is the
      constant); see `variable_names` for the order of the variables.

    Build one with `NARXStructure.polynomial` (every monomial up to a degree) and
    narrow it with `select` (what the structure selection of `jaxcmsd.frols` and
    `jaxcmsd.stlsq` returns).

    **Raises:** `ValueError` for negative lags, no regressor variable, no term, or
    terms that repeat or name a variable that does not exist.
    """

    n_outputs: int = eqx.field(static=True)
    n_inputs: int = eqx.field(static=True)
    output_lags: int = eqx.field(static=True)
    input_lags: int = eqx.field(static=True)
    current_input: bool = eqx.field(static=True)
    terms: tuple[tuple[int, ...], ...] = eqx.field(static=True)

    def __init__(
        self,
        n_outputs: int,
        n_inputs: int,
        output_lags: int,
        input_lags: int,
        current_input: bool,
        terms,
    ):
        self.n_outputs = _integer(n_outputs, "n_outputs", 1)
        self.n_inputs = _integer(n_inputs, "n_inputs", 1)
        self.output_lags = _integer(output_lags, "output_lags", 0)
        self.input_lags = _integer(input_lags, "input_lags", 0)
        self.current_input = bool(current_input)
        n_vars = self.n_variables
        if n_vars == 0:
            raise ValueError(
                "a NARX structure needs at least one regressor variable: output_lags "
                "or input_lags >= 1, or current_input=True"
            )
        terms = [tuple(t) for t in terms]
        # Linear in the indices, at C speed for plain ints (the usual case; the
        # table may hold millions): each index checked once, not through attributes.
        if not all(type(v) is int for t in terms for v in t):
            terms = [
                tuple(_integer(v, "a term's variable index", 0) for v in t)
                for t in terms
            ]
        # (A term already sorted, as every one `polynomial` gives, is kept: one
        # table in memory, not two.)
        terms = tuple(t if t == u else u for t in terms for u in (tuple(sorted(t)),))
        if not terms:
            raise ValueError("a NARX structure needs at least one term")
        for t in terms:
            if t and t[0] < 0:
                raise ValueError(
                    f"a term's variable index must be an integer >= 0, got {t[0]}"
                )
            if t and t[-1] >= n_vars:
                raise ValueError(
                    f"NARX term {t} names a variable outside [0, {n_vars})"
                )
        if len(set(terms)) != len(terms):
            raise ValueError("NARX terms must be distinct")
        self.terms = terms

    @classmethod
    def polynomial(
        cls,
        output_lags: int,
        input_lags: int,
        degree: int,
        *,
        n_outputs: int = 1,
        n_inputs: int = 1,
        current_input: bool = True,
        constant: bool = True,
        max_input_degree: int | None = None,
    ) -> "NARXStructure":
        """Every monomial of the regressor variables of degree 0 (the constant, if
        `constant`) to `degree`, ordered by degree: without a limit on the input
        degree, ``C(v + d, d)`` terms for ``v`` variables (220 for ``na = nb = 4``
        with ``u[k]``, degree 3).

        `max_input_degree` keeps only the monomials of at most that degree in the
        input variables (``None``: no limit; ``1``: the model is affine in the
        input). For a plant that is affine in its input with a polynomial
        nonlinearity (a force on a cubic spring), the sampled map has products of
        inputs only through the nonlinearity, at higher orders of the sample time.
        On the Silverbox a limit of 2 extrapolated better on the test arrow, where
        the limit was chosen (`benchmarks/silverbox.py`).

        The number of terms is computed from the arguments first (exactly, by the
        closed form), and a table that cannot fit in memory is refused before any
        term is built.

        **Raises:** `ValueError` for a bad argument, or for more terms than fit in
        the memory of the default device (`jaxcmsd` has no fixed limit)."""
        degree = _integer(degree, "degree", 1)
        n_y = _integer(n_outputs, "n_outputs", 1) * _integer(
            output_lags, "output_lags", 0
        )
        n_u = _integer(n_inputs, "n_inputs", 1) * (
            _integer(input_lags, "input_lags", 0) + bool(current_input)
        )
        n_vars = n_y + n_u
        cap = (
            degree
            if max_input_degree is None
            else _integer(max_input_degree, "max_input_degree", 0)
        )
        lowest = 0 if constant else 1
        if n_vars:  # (none: the constructor's error)
            words = _term_words(degree)
            stop = max(_BEYOND_BYTES // (8 * words), 1)
            count = _polynomial_count(n_y, n_u, degree, lowest, cap, stop)
            shown = f"more than {stop:,}" if count is None else f"{count:,}"
            check_fits(
                f"NARXStructure.polynomial: {shown} terms of degree up to "
                f"{count_text(degree)} in {count_text(n_vars)} variables (a table of "
                f"{count_text(words)} words a term at most)",
                (stop + 1 if count is None else count, words),
                np.int64,
            )
        if cap >= degree or n_u == 0:
            terms = [
                t
                for d in range(lowest, degree + 1)
                for t in itertools.combinations_with_replacement(range(n_vars), d)
            ]
        else:
            terms = [
                t
                for d in range(lowest, degree + 1)
                for t in _capped_monomials(n_y, n_vars, d, cap)
            ]
        return cls(n_outputs, n_inputs, output_lags, input_lags, current_input, terms)

    @property
    def n_variables(self) -> int:
        """The length of ``z_k``."""
        return self.n_outputs * self.output_lags + self.n_inputs * (
            self.input_lags + self.current_input
        )

    @property
    def n_terms(self) -> int:
        return len(self.terms)

    @property
    def degree(self) -> int:
        return max(len(t) for t in self.terms)

    @property
    def max_lag(self) -> int:
        """``max(na, nb)``: the first sample whose regressor the data fully give."""
        return max(self.output_lags, self.input_lags)

    def variable_names(self, output_names=None, input_names=None) -> list[str]:
        """Names of the regressor variables, ``y[k-1]``, ``u[k]`` (``y2[k-1]`` for
        several outputs, or the given channel names)."""
        ys = _channel_names(output_names, self.n_outputs, "y")
        us = _channel_names(input_names, self.n_inputs, "u")
        first = 0 if self.current_input else 1
        return [f"{y}[k-{i}]" for y in ys for i in range(1, self.output_lags + 1)] + [
            f"{u}[k]" if i == 0 else f"{u}[k-{i}]"
            for u in us
            for i in range(first, self.input_lags + 1)
        ]

    def term_names(self, output_names=None, input_names=None) -> list[str]:
        """A name per term: ``"1"``, ``"y[k-1]"``, ``"y[k-1]^2 u[k]"``."""
        names = self.variable_names(output_names, input_names)
        out = []
        for t in self.terms:
            if not t:
                out.append("1")
                continue
            parts = []
            for v, group in itertools.groupby(t):
                power = len(list(group))
                parts.append(names[v] + (f"^{power}" if power > 1 else ""))
            out.append(" ".join(parts))
        return out

    def select(self, indices) -> "NARXStructure":
        """The structure with only the terms at `indices` (in that order)."""
        indices = [
            _integer(i, "select: an index", 0) for i in np.asarray(indices).reshape(-1)
        ]
        if any(not 0 <= i < self.n_terms for i in indices):
            raise ValueError(
                f"select: indices must be in [0, {self.n_terms}), got {indices}"
            )
        if len(set(indices)) != len(indices):
            raise ValueError(f"select: indices must be distinct, got {indices}")
        return NARXStructure(
            self.n_outputs,
            self.n_inputs,
            self.output_lags,
            self.input_lags,
            self.current_input,
            [self.terms[i] for i in indices],
        )

    # --- the regressor ---------------------------------------------------------------

    def _gather_index(self):
        """`(n_terms, degree)` indices into ``[z, 1]``: each term's variables, padded
        with the index of the appended 1."""
        terms = self.terms
        d = max(len(t) for t in terms)
        index = np.full((len(terms), d), self.n_variables, int)
        for i, t in enumerate(terms):
            index[i, : len(t)] = t
        return index

    def phi(self, z):
        """The terms ``phi(z)`` of regressor variables `z` `(..., n_variables)`;
        shape `(..., n_terms)`."""
        z = jnp.asarray(z)
        if z.shape[-1:] != (self.n_variables,):
            raise ValueError(
                f"phi needs z of shape (..., {self.n_variables}), got {z.shape}"
            )
        padded = jnp.concatenate([z, jnp.ones(z.shape[:-1] + (1,), z.dtype)], -1)
        return jnp.prod(padded[..., self._gather_index()], axis=-1)

    def _check_channels(self, outputs, inputs, what, same_length=True):
        """`outputs` `(N, n_outputs)` and `inputs` `(N, n_inputs)` as arrays."""
        outputs, inputs = jnp.asarray(outputs), jnp.asarray(inputs)
        if (
            outputs.ndim != 2
            or inputs.ndim != 2
            or outputs.shape[1] != self.n_outputs
            or inputs.shape[1] != self.n_inputs
            or (same_length and outputs.shape[0] != inputs.shape[0])
        ):
            raise ValueError(
                f"{what} needs outputs (N, {self.n_outputs}) and inputs "
                f"(N, {self.n_inputs})"
                + (" of one length" if same_length else "")
                + f"; got {outputs.shape} and {inputs.shape}"
            )
        return outputs, inputs

    def _check_data(self, outputs, inputs, what):
        outputs, inputs = self._check_channels(outputs, inputs, what)
        if outputs.shape[0] <= self.max_lag:
            raise ValueError(
                f"{what} needs more than max_lag = {self.max_lag} samples, got "
                f"{outputs.shape[0]}"
            )
        rows = outputs.shape[0] - self.max_lag
        check_fits(
            f"{what}: the {self.n_variables:,} lagged variables of {rows:,} samples",
            (rows, self.n_variables),
            jnp.result_type(outputs, inputs),
        )
        return outputs, inputs

    def variables(self, outputs, inputs):
        """``z_k`` for ``k = max_lag .. N-1``, shape `(N - max_lag, n_variables)`."""
        outputs, inputs = self._check_data(outputs, inputs, "variables")
        return _variables(self, outputs, inputs)

    def regressors(self, data: IODataset):
        """Regressors and targets of a dataset: ``phi(z_k)`` and ``y[k]`` for
        ``k = max_lag .. N-1``.

        **Returns:** `(Phi, Y)`, shapes `(N - max_lag, n_terms)` and
        `(N - max_lag, n_outputs)`.
        """
        outputs, inputs = self._check_data(data.outputs, data.inputs, "regressors")
        rows = outputs.shape[0] - self.max_lag
        check_fits(
            f"regressors: the regressor matrix of {rows:,} samples x {self.n_terms:,} "
            "terms",
            (rows, self.n_terms),
            jnp.result_type(outputs, inputs),
        )
        return _regressors(self, outputs, inputs)


def _channel_names(names, count, stem):
    if names is None:
        return [stem] if count == 1 else [f"{stem}{i + 1}" for i in range(count)]
    names = [str(n) for n in names]
    if len(names) != count:
        raise ValueError(f"need {count} {stem} channel names, got {names}")
    return names


def _lag_stack(x, lags, first, start):
    """Columns ``x[k - i]`` for ``i = first..lags`` (per channel, channel-major), for
    ``k = start .. N-1``: shape `(N - start, channels * (lags - first + 1))`."""
    n = x.shape[0]
    cols = [
        x[start - i : n - i, c]
        for c in range(x.shape[1])
        for i in range(first, lags + 1)
    ]
    if not cols:
        return jnp.zeros((n - start, 0), x.dtype)
    return jnp.stack(cols, axis=1)


@eqx.filter_jit
def _variables(structure: NARXStructure, outputs, inputs):
    start = structure.max_lag
    first = 0 if structure.current_input else 1
    return jnp.concatenate(
        [
            _lag_stack(outputs, structure.output_lags, 1, start),
            _lag_stack(inputs, structure.input_lags, first, start),
        ],
        axis=1,
    )


@eqx.filter_jit
def _regressors(structure: NARXStructure, outputs, inputs):
    z = _variables(structure, outputs, inputs)
    return structure.phi(z), outputs[structure.max_lag :]


class NARXModel(eqx.Module):
    """A polynomial NARX model: a `NARXStructure` and its coefficients.

    **Fields:** `structure` (static); `theta`, shape `(n_terms, n_outputs)`:
    ``y[k] = theta^T phi(z_k)``. A leaf, so the model is differentiable in it (what
    `jaxcmsd.refine_free_run` uses) and a batch of models can be vmapped.

    **Raises:** `ValueError` for a `theta` of the wrong shape, or one given as a
    concrete array that is not finite.
    """

    structure: NARXStructure
    theta: jax.Array

    def __init__(self, structure: NARXStructure, theta):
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

    def unstandardise(self, output_mean, output_std, input_mean, input_std):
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

    def equations(self, output_names=None, input_names=None, *, precision=6) -> str:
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

    def predict(self, data: IODataset):
        """One-step-ahead prediction of ``y[k]``, ``k = max_lag .. N-1``, from the
        measured outputs and inputs; shape `(N - max_lag, n_outputs)`."""
        phi, _ = self.structure.regressors(data)
        return phi @ self.theta.astype(phi.dtype)

    def simulate(
        self,
        inputs,
        initial_outputs,
        *,
        escape_radius=st.ESCAPE_RADIUS,
        return_status=False,
    ):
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

    def free_run(self, data: IODataset, init: int | None = None, **kwargs):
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

    def companion_state(self, outputs, inputs, k: int):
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
    # sensitivity recursion of `jaxcmsd._narx_fit` reads it.
    return jnp.concatenate([y0, ys]), code, oks
