"""The structure of a NARX model: which lagged outputs and inputs it regresses on
and which monomials of them (the terms), with the tables and size checks that build
it, and the regressor matrix it makes of a record.

The output of sample k is predicted from the *regressor variables*

    z_k = [y_1[k-1], ..., y_1[k-na], y_2[k-1], ..., u_1[k], ..., u_1[k-nb], ...]

(``u[k]`` only with `current_input=True`), by the polynomial

    y[k] = theta^T phi(z_k),    phi(z) = the monomials of z of degree 0..d,

one coefficient column per output (all outputs share the regressor, as the state
equations of `jaxcmsd.Structure` do, so one least-squares or RLS covariance serves
all of them). A *term* is a monomial, stored as the sorted tuple of its variables'
indices in ``z`` (``()`` is the constant): terms nonlinear in the input are allowed.
"""

import itertools
import math
from collections.abc import Iterable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, Real

from .._custom_types import (
    check_fits,
    count_text,
)
from .._data import IODataset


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
        terms: Iterable[Iterable[int | np.integer]],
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

    def variable_names(
        self,
        output_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
    ) -> list[str]:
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

    def term_names(
        self,
        output_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
    ) -> list[str]:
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

    def select(self, indices: Sequence[int] | Int[ArrayLike, "..."]) -> "NARXStructure":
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

    def phi(
        self, z: Real[ArrayLike, "*batch n_variables"]
    ) -> Float[Array, "*batch n_terms"]:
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

    def variables(
        self, outputs: Real[ArrayLike, "N ny"], inputs: Real[ArrayLike, "N nu"]
    ) -> Float[Array, "M n_variables"]:
        """``z_k`` for ``k = max_lag .. N-1``, shape `(N - max_lag, n_variables)`."""
        outputs, inputs = self._check_data(outputs, inputs, "variables")
        return _variables(self, outputs, inputs)

    def regressors(
        self, data: IODataset
    ) -> tuple[Float[Array, "M n_terms"], Float[Array, "M ny"]]:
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
