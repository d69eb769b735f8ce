"""NARX holes of the second hostile review (issue 37, item 7 and part of item 9),
kept closed.

- Memory from a small argument: a structure's terms, its regressor, its lagged
  variables, its companion form and its raw-unit expansion are sized from the
  arguments (closed forms, exact integers) and refused by `check_fits` before
  anything is built; the command line refuses more than its documented limits.
  Huge sizes are never allocated: the refusals run under `jax.eval_shape`, or are
  of tables that would need terabytes.
- An over-parameterised or rank-deficient regression warns instead of reporting a
  perfect fit in silence (and the command line says so on one line).
- `escape_radius` NaN (or <= 0) is refused, not a switched-off divergence check.
- Negative or NaN tolerances of `refine_free_run` and `fit_parameters` are refused.
"""

import contextlib
import io
import itertools
import math
import re
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc
from jaxcmsd import _custom_types, cli
from jaxcmsd.systems import Duffing

RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)
F64 = jnp.float64


def _record(n, seed=0, dtype=np.float64):
    """A record of a stable NARX system, y[k] = 0.5 y[k-1] + u[k-1] + 0.1 u[k-1]^2."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, n)
    y = np.zeros(n)
    for k in range(1, n):
        y[k] = 0.5 * y[k - 1] + u[k - 1] + 0.1 * u[k - 1] ** 2
    return jc.IODataset(y.astype(dtype), u.astype(dtype), 1.0)


def _noise(n, dtype=np.float64):
    """A record of white noise: no model explains it."""
    yu = np.random.default_rng(0).normal(size=(n, 2)).astype(dtype)
    return jc.IODataset(yu[:, 1], yu[:, 0], 1.0)


def _spec(dtype, *shape):
    return jax.ShapeDtypeStruct(shape, dtype)


# --- item 7: sizes from the arguments ------------------------------------------------


def _brute_count(na, nb, degree, ny, nu, current, constant, cap):
    n_y = ny * na
    n_vars = n_y + nu * (nb + current)
    return sum(
        1
        for d in range(0 if constant else 1, degree + 1)
        for t in itertools.combinations_with_replacement(range(n_vars), d)
        if cap is None or sum(v >= n_y for v in t) <= cap
    )


@pytest.mark.parametrize(
    "na, nb, degree, ny, nu, current, constant, cap",
    [
        (2, 2, 3, 1, 1, True, True, None),
        (2, 2, 3, 1, 1, False, False, None),
        (4, 6, 3, 1, 1, True, True, 2),
        (2, 1, 4, 2, 1, True, False, 1),
        (0, 3, 3, 1, 2, True, True, 0),
        (3, 0, 5, 1, 1, False, True, 0),
        (0, 0, 6, 1, 1, True, False, 2),
        (1, 2, 2, 1, 1, True, True, 7),
    ],
)
def test_polynomial_counts_its_terms_before_building_them(
    monkeypatch, na, nb, degree, ny, nu, current, constant, cap
):
    """With no memory at all every structure is refused, and the refusal quotes the
    closed-form count, which is the number of terms enumeration gives."""
    expected = _brute_count(na, nb, degree, ny, nu, current, constant, cap)
    built = jc.NARXStructure.polynomial(
        na, nb, degree, n_outputs=ny, n_inputs=nu, current_input=current,
        constant=constant, max_input_degree=cap,
    )  # fmt: skip
    assert built.n_terms == expected
    monkeypatch.setattr(_custom_types, "_memory_bytes", lambda: 1)
    with pytest.raises(ValueError, match=rf"polynomial: {expected:,} terms"):
        jc.NARXStructure.polynomial(
            na, nb, degree, n_outputs=ny, n_inputs=nu, current_input=current,
            constant=constant, max_input_degree=cap,
        )  # fmt: skip


@pytest.mark.parametrize(
    "args, kwargs, count",
    [
        ((200, 200, 5), {}, math.comb(406, 5)),
        ((200, 200, 5), dict(constant=False), math.comb(406, 5) - 1),
        (
            (200, 200, 5),
            dict(max_input_degree=1),
            math.comb(205, 5) + 201 * math.comb(204, 4),
        ),
        ((2, 2, 10**6), {}, math.comb(10**6 + 5, 5)),
        ((10**9, 0, 3), {}, math.comb(10**9 + 4, 3)),
    ],
)
def test_polynomial_refuses_a_table_beyond_memory_before_enumerating(
    monkeypatch, args, kwargs, count
):
    # The review's case: NARXStructure.polynomial(200, 200, 5) allocated 3.5 GB
    # before failing. Enumeration must not even start.
    def enumerated(*a, **k):
        raise AssertionError("the terms were enumerated")

    monkeypatch.setattr(itertools, "combinations_with_replacement", enumerated)
    with pytest.raises(ValueError, match=rf"polynomial: {count:,} terms.* needs"):
        jc.NARXStructure.polynomial(*args, **kwargs)


def test_polynomial_refuses_a_huge_capped_count_without_summing_it_all(monkeypatch):
    # 10**12 as the input-degree cap below a degree of 10**12 + 1: the sum over
    # input degrees would have 10**12 terms; the count stops once past any memory.
    def enumerated(*a, **k):
        raise AssertionError("the terms were enumerated")

    monkeypatch.setattr(itertools, "combinations_with_replacement", enumerated)
    with pytest.raises(ValueError, match=r"polynomial: more than .* terms"):
        jc.NARXStructure.polynomial(
            1, 1, 10**12 + 1, max_input_degree=10**12, current_input=False
        )


@pytest.mark.parametrize("dtype", [jnp.float32, F64])
def test_regressor_beyond_memory_is_refused_when_the_data_are_known(dtype):
    s = jc.NARXStructure.polynomial(20, 20, 3)  # 13,244 terms
    n = 10**7  # a regressor of 1.3e11 values: terabytes

    def fit(y, u):
        return jc.fit_narx(jc.IODataset(y, u, 1.0), s).theta

    with pytest.raises(ValueError, match=r"regressors: .*\(9999980, 13244\)"):
        jax.eval_shape(fit, _spec(dtype, n, 1), _spec(dtype, n, 1))
    for select in (
        lambda d: jc.frols(d, s, max_terms=5).model.theta,
        lambda d: jc.stlsq(d, s, threshold=0.1).theta,
    ):
        with pytest.raises(ValueError, match="regressors: "):
            jax.eval_shape(
                lambda y, u: select(jc.IODataset(y, u, 1.0)),
                _spec(dtype, n, 1),
                _spec(dtype, n, 1),
            )


def test_lagged_variables_beyond_memory_are_refused():
    s = jc.NARXStructure.polynomial(10**4, 0, 1, current_input=False)
    n = 10**8  # (N - 10**4) x 10**4 lagged outputs: 8 TB
    with pytest.raises(ValueError, match=r"variables: .*\(99990000, 10000\)"):
        jax.eval_shape(s.variables, _spec(F64, n, 1), _spec(F64, n, 1))


def test_free_run_input_lags_beyond_memory_are_refused():
    s = jc.NARXStructure(1, 1, 0, 10**4, False, [(0,), (9999,)])
    model = jc.NARXModel(s, np.zeros((2, 1)))
    n = 10**8
    with pytest.raises(ValueError, match=r"simulate: .*\(99990000, 10000\)"):
        jax.eval_shape(
            lambda u, y0: model.simulate(u, y0, return_status=True),
            _spec(F64, n, 1),
            _spec(F64, 10**4, 1),
        )


def test_frols_selection_path_beyond_memory_is_refused():
    # 10**6 candidates and 10**6 steps: the path's projections would be 8 TB.
    s = jc.NARXStructure.polynomial(10**6 - 1, 0, 1, constant=False)
    n = 10**6 + 10
    for method in ("mgs", "gram"):
        with pytest.raises(ValueError, match=r"frols: .*\(1000000, 1000000\)"):
            jax.eval_shape(
                lambda y, u: (
                    jc.frols(
                        jc.IODataset(y, u, 1.0), s, max_terms=10**6, method=method
                    ).model.theta
                ),
                _spec(F64, n, 1),
                _spec(F64, n, 1),
            )


def test_refinement_jacobian_beyond_memory_is_refused(monkeypatch):
    # Two outputs: Levenberg-Marquardt's Jacobian, (2 x 199) residuals x (2 x 5)
    # coefficients, is four times the regressor, 199 x 5. With memory between the
    # two, the regressor is fine and the Jacobian is refused before any stage.
    rng = np.random.default_rng(2)
    data = jc.IODataset(rng.normal(size=(200, 2)), rng.normal(size=200), 1.0)
    s = jc.NARXStructure.polynomial(1, 1, 1, n_outputs=2)
    model = jc.fit_narx(data, s)
    monkeypatch.setattr(_custom_types, "_memory_bytes", lambda: 16_000)
    with pytest.raises(
        ValueError, match=r"refine_free_run: the Jacobian of 398 residuals x 10 coeff"
    ):
        jc.refine_free_run(model, data)


def test_companion_form_beyond_memory_is_refused():
    # Degree 30 on the state [1, y[k-1], u[k-1]]: A_30 has 3 * 3**30 entries.
    s = jc.NARXStructure.polynomial(1, 1, 30, current_input=False)
    with pytest.raises(ValueError, match="to_polynomial_model: "):
        jax.eval_shape(
            lambda th: jc.NARXModel(s, th).to_polynomial_model(),
            _spec(F64, s.n_terms, 1),
        )


def test_unstandardise_of_a_high_power_expands_by_multiplicity():
    # y[k-1]^30 expanded over the subsets of its 30 factors is 2**30 products; by
    # the binomial theorem it is 31 terms.
    s = jc.NARXStructure(1, 1, 1, 0, False, [(0,) * 30])
    mu, sd = 0.3, 2.0
    raw = jc.NARXModel(s, np.ones((1, 1))).unstandardise(mu, sd, 0.0, 1.0)
    assert raw.structure.terms == tuple((0,) * k for k in range(31))
    # y = mu + sd ((z - mu) / sd)^30: the coefficient of z^k.
    want = [sd * math.comb(30, k) * sd**-k * (-mu / sd) ** (30 - k) for k in range(31)]
    want[0] += mu
    np.testing.assert_allclose(np.asarray(raw.theta)[:, 0], want, rtol=1e-12)


def test_structure_from_terms_keeps_its_checks_on_a_large_table():
    # 100,000 terms of degree 4 in one structure: the checks of every index (the
    # same errors, the same sorted integer tuples) on the fast path too.
    terms = list(itertools.islice(
        itertools.combinations_with_replacement(range(60), 4), 100_000
    ))  # fmt: skip
    s = jc.NARXStructure(1, 1, 30, 29, True, terms)
    assert s.n_terms == 100_000 and s.terms[-1] == terms[-1]
    with pytest.raises(ValueError, match=r"term \(0, 60\) names a variable outside"):
        jc.NARXStructure(1, 1, 30, 29, True, terms[:10] + [(60, 0)])
    with pytest.raises(ValueError, match="variable index must be an integer"):
        jc.NARXStructure(1, 1, 30, 29, True, terms[:10] + [(1.5,)])
    with pytest.raises(ValueError, match="variable index must be an integer"):
        jc.NARXStructure(1, 1, 30, 29, True, [(True,)])
    mixed = jc.NARXStructure(1, 1, 1, 1, True, [(2.0, 0), (np.int64(1),)])
    assert mixed.terms == ((0, 2), (1,)) and type(mixed.terms[1][0]) is int


# --- item 7 on the command line ----------------------------------------------------


@pytest.fixture
def small_csv(tmp_path):
    """The review's 12-row CSV."""
    rng = np.random.default_rng(0)
    rows = "\n".join(f"{a!r},{b!r}" for a, b in rng.normal(size=(12, 2)).tolist())
    path = tmp_path / "io.csv"
    path.write_text("u,y\n" + rows + "\n")
    return path


@pytest.fixture
def no_narx_work(monkeypatch):
    """Building a structure or fitting one fails the test."""

    def started(*args, **kwargs):
        raise AssertionError("the work started")

    monkeypatch.setattr(jc.NARXStructure, "polynomial", started)
    for name in ("fit_narx", "frols", "stlsq"):
        monkeypatch.setattr(jc, name, started)


def _cli(argv):
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue().splitlines()


def _identify(csv, tmp_path, spec):
    return [
        "identify", "--data", csv, "--input", "u", "--output", "y", "--dt", "0.1",
        "--structure", spec, "--out", tmp_path / "m.npz",
    ]  # fmt: skip


@pytest.mark.parametrize(
    "spec, message",
    [
        # The review's cases: 324,632 terms (50 s, 1.4 GB), 8,259,888 terms (19 GB).
        ("narx:2:2:30", r"324,632 terms: more than the command line's limit of 10,000"),
        ("narx:2:2:60", r"8,259,888 terms: more than the command line's limit"),
        (
            "narx:10000000000:10000000000:3",
            rf"{math.comb(2 * 10**10 + 4, 3):,} terms: more than the command line's",
        ),
        ("narx:1000:1000:1000", r"over 10,000 terms: more than the command line's"),
        # Few terms, each of a huge degree: a table of 5001 x 5000 entries.
        ("narx:0:0:5000", r"5,001 terms of degree up to 5,000, a table of "),
    ],
)
def test_cli_refuses_structures_past_the_term_limits_before_building(
    small_csv, tmp_path, no_narx_work, spec, message
):
    code, _, err = _cli(_identify(small_csv, tmp_path, spec))
    assert code == 2 and len(err) == 1, err
    assert re.search(message, err[0]), err[0]
    assert "lower DEGREE" in err[0] and "jaxcmsd.NARXStructure" in err[0], err[0]
    assert not (tmp_path / "m.npz").exists()


def test_cli_term_limit_is_in_the_help():
    assert "NARX terms <= 10,000" in " ".join(cli._args.LIMITS_HELP.split())


# --- item 9: over-parameterised fits warn --------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("method", ["lstsq", "rls"])
def test_fit_narx_with_more_terms_than_equations_warns(dtype, method):
    data = _noise(12, dtype)
    s = jc.NARXStructure.polynomial(2, 2, 3)  # 56 terms, 10 equations
    with pytest.warns(UserWarning, match=r"fit_narx: 56 terms but only 10 equations"):
        if method == "rls" and dtype == np.float32:
            # RLS cannot even keep this information matrix positive definite in
            # float32: the warning comes first, then RLS's own error.
            with pytest.raises(RUNTIME_ERRORS, match="rls: the information matrix"):
                jc.fit_narx(data, s, method=method)
        else:
            assert np.all(np.isfinite(jc.fit_narx(data, s, method=method).theta))


def test_fit_narx_with_rank_deficient_regressors_warns():
    rng = np.random.default_rng(1)
    # A constant input: u[k], u[k-1] and the constant are one column.
    data = jc.IODataset(rng.normal(size=300), np.ones(300), 1.0)
    s = jc.NARXStructure.polynomial(1, 1, 1)  # 1, y[k-1], u[k], u[k-1]
    with pytest.warns(UserWarning, match=r"fit_narx: .*rank 2 of 4 terms"):
        jc.fit_narx(data, s)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_well_posed_fit_does_not_warn(dtype):
    data = _record(300, dtype=dtype)
    s = jc.NARXStructure.polynomial(1, 1, 2, current_input=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = jc.fit_narx(data, s)
        jc.frols(data, s, max_terms=4, criterion="bic")
        jc.stlsq(data, s, threshold=0.01)
    names = s.term_names()
    theta = np.asarray(model.theta)[:, 0]
    for term, value in (("y[k-1]", 0.5), ("u[k-1]", 1.0), ("u[k-1]^2", 0.1)):
        assert abs(theta[names.index(term)] - value) < 1e-4


def test_selection_that_interpolates_the_data_warns():
    data = _noise(12)
    s = jc.NARXStructure.polynomial(2, 2, 3)
    with pytest.warns(UserWarning, match=r"frols: 10 terms .*10 equations"):
        jc.frols(data, s, max_terms=20)
    with pytest.warns(UserWarning, match=r"stlsq: .* but only 10 equations"):
        jc.stlsq(data, s, threshold=0.0)


def test_cli_prints_the_warning_as_one_line(small_csv, tmp_path):
    code, out, err = _cli(_identify(small_csv, tmp_path, "narx:2:2:3"))
    assert code == 0, err
    assert len(err) == 1, err
    assert err[0].startswith(
        "jaxcmsd identify: warning: fit_narx: 56 terms but only 10 equations"
    ), err[0]
    assert "identified a NARX model of 56 terms" in out


# --- item 9: escape_radius ---------------------------------------------------------


def _model_and_data():
    data = _record(60)
    return jc.fit_narx(data, jc.NARXStructure.polynomial(1, 1, 2)), data


@pytest.mark.parametrize("bad", [np.nan, 0.0, -1.0, -np.inf, np.array([1.0, 2.0])])
def test_escape_radius_nan_or_not_positive_is_refused(bad):
    model, data = _model_and_data()
    with pytest.raises(ValueError, match="evaluate_narx: escape_radius must be"):
        jc.evaluate_narx(model, data, escape_radius=bad)
    with pytest.raises(ValueError, match="NARXModel.simulate: escape_radius must be"):
        model.simulate(data.inputs, data.outputs[:1], escape_radius=bad)
    with pytest.raises(ValueError, match="escape_radius must be"):
        model.free_run(data, escape_radius=bad, return_status=True)


def test_escape_radius_traced_nan_is_a_run_time_error():
    model, data = _model_and_data()

    def run(r):
        return model.simulate(
            data.inputs, data.outputs[:1], escape_radius=r, return_status=True
        )[0]

    with pytest.raises(RUNTIME_ERRORS, match="escape_radius must be"):
        jax.block_until_ready(jax.jit(run)(jnp.nan))
    np.testing.assert_allclose(
        jax.jit(run)(1e3), model.free_run(data, init=1), rtol=1e-12, atol=1e-12
    )


def test_escape_radius_inf_means_no_escape_check():
    model, data = _model_and_data()
    fit = jc.evaluate_narx(model, data, escape_radius=np.inf)
    assert int(fit.free_run_status) == jc.SUCCESS
    np.testing.assert_allclose(
        fit.simulated, jc.evaluate_narx(model, data).simulated, rtol=0, atol=0
    )
    # A tiny radius still flags the run.
    tiny = jc.evaluate_narx(model, data, escape_radius=1e-9)
    assert int(tiny.free_run_status) == jc.ESCAPED


# --- item 9: tolerances ------------------------------------------------------------


@pytest.mark.parametrize("name", ["rtol", "atol"])
@pytest.mark.parametrize("bad", [-1e-8, np.nan, np.inf, "1e-8"])
def test_refine_free_run_refuses_a_bad_tolerance(name, bad):
    model, data = _model_and_data()
    with pytest.raises(ValueError, match=rf"refine_free_run: {name} must be a finite"):
        jc.refine_free_run(model, data, **{name: bad})


@pytest.mark.parametrize("name", ["rtol", "atol"])
@pytest.mark.parametrize("bad", [-1.0, np.nan, np.inf])
def test_fit_parameters_refuses_a_bad_tolerance(name, bad):
    system = Duffing(m=1.0, c=0.3, k=2.0, alpha=0.8)
    data = jc.Dataset(np.zeros((11, 2)), np.zeros((10, 1)), 0.05)
    with pytest.raises(ValueError, match=rf"^{name} must be a finite number >= 0"):
        jc.fit_parameters(system, data, free=("k",), **{name: bad})


@pytest.mark.parametrize("bad", [-1e-3, np.nan])
def test_identifiability_thresholds_refuse_a_bad_rtol(bad):
    report = jc.Identifiability(
        ("a", "b"), jnp.array([1.0, 1e-4]), jnp.eye(2, dtype=F64)
    )
    for method in (report.rank, report.weak, report.to_json):
        with pytest.raises(ValueError, match="rtol must be a finite number >= 0"):
            method(rtol=bad)
    assert int(report.rank(rtol=1e-3)) == 1 and len(report.weak(rtol=1e-3)) == 1
