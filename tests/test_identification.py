"""The paper's identification (Tables II and III, ERRATA notes 4, 7, 9) and what a
persistently exciting experiment with a degree-3 structure achieves (note 8)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc
from jaxcmsd import paper
from jaxcmsd.paper import _studies


@pytest.fixture(scope="module")
def paper_ident():
    return {
        c: _studies.identify_paper(c, 3000, jnp.float64) for c in ("printed", "table3")
    }


def test_paper_experiment_is_rank_13_of_19_and_says_why(paper_ident):
    for ident in paper_ident.values():
        d = ident.diagnostics
        assert (d.rank, d.n_columns) == (13, 19)
        assert not d.full_rank and d.condition == float("inf")
        relations = {g.relation for g in d.collinear_groups}
        assert "u2 = 0.6·u1" in relations
        assert "x1·x2 appears twice" in relations
        assert {f"u2·{s} = 0.6·u1·{s}" for s in paper.STATE_NAMES} <= relations
        assert any("rank 13 of 19" in w for w in d.warnings)


def test_b0_is_not_identified_from_the_paper_experiment(paper_ident):
    b0 = np.asarray(paper_ident["printed"].model.B[0])
    # ERRATA note 7: b0_21 ~ 0.0074 and b0_22 ~ 0.0044 where the truth is 0.01 and 0,
    # while the identified combination b0_21 + 0.6 b0_22 is right.
    np.testing.assert_allclose(b0[1], [0.0074, 0.0044], atol=1e-4)
    params = jc.CMSDParams()
    _, bd = jc.zoh_discretise(*jc.linearised_plant(params, jnp.float64), 0.01)
    np.testing.assert_allclose(
        b0[1, 0] + 0.6 * b0[1, 1], bd[1, 0] + 0.6 * bd[1, 1], rtol=1e-3
    )


def test_table3_convention_reproduces_the_printed_second_mass_rows(paper_ident):
    rows = {r.name: r for r in _studies.table3(paper_ident["table3"]).rows}
    for name in ("a41", "a43", "a44", "a11", "a21", "a23", "a33", "a34"):
        np.testing.assert_allclose(rows[name].ours[-1], rows[name].paper[-1], atol=6e-4)
    printed = {r.name: r for r in _studies.table3(paper_ident["printed"]).rows}
    # With m2 = 2 as printed, a41 is four times smaller than the paper's 0.0196.
    assert abs(printed["a41"].ours[-1] - 0.005) < 2e-4
    assert abs(rows["a41"].ours[-1] - 0.0196) < 6e-4


def test_table2_one_step_and_free_run(paper_ident):
    for ident in paper_ident.values():
        t2 = _studies.table2(ident)
        for state, row in t2.rows.items():
            assert row.one_step.mse < 1e-8
            assert row.one_step.vaf > 99.9999
            assert 99.8 < row.free_run.vaf < 99.999
            # ERRATA note 9: the printed x2 MSE with VAF 93.7 % needs var(x2) ~ 2e-8.
            assert t2.state_variance[state] > 1e-3
        assert t2.free_run_status == jc.SUCCESS


@pytest.fixture(scope="module")
def beyond():
    return _studies.beyond_paper("printed", 3000, jnp.float64, jax.random.key(0))


def test_degree3_on_multisine_meets_the_targets(beyond):
    d3 = beyond.degree3
    assert d3.n_params == 44 and d3.rank == 44
    assert d3.condition < 1e4
    for state in paper.STATE_NAMES:
        assert d3.validation.states[state].free_run.vaf >= 99.999
    assert d3.b0_relative_error <= 1e-3
    ps = beyond.paper_structure
    assert ps.rank == 18  # x1·x2 twice is the only defect left with independent inputs
    assert min(ps.validation.states[s].free_run.vaf for s in paper.STATE_NAMES) < 99.99


def test_noise_study_is_vmapped_and_reports_bias_and_spread():
    ns = _studies.noise_study(
        "printed",
        600,
        jnp.float64,
        jax.random.key(2),
        stds=(1e-4, 1e-3),
        forgettings=(1.0, 0.99),
        n_realisations=8,
    )
    assert len(ns.rows) == 4
    rows = {(r.noise_std, r.forgetting): r for r in ns.rows}
    assert all(r.realisations == 8 and r.failed == 0 for r in ns.rows)
    # More noise, more spread; a shorter memory, more spread.
    assert rows[(1e-3, 1.0)].b0_spread_rel > rows[(1e-4, 1.0)].b0_spread_rel
    assert rows[(1e-4, 0.99)].b0_spread_rel > rows[(1e-4, 1.0)].b0_spread_rel


def test_identify_rejects_a_mismatched_structure():
    data = jc.paper_experiment(n_samples=20)
    with pytest.raises(ValueError, match="the structure has n=3"):
        jc.identify(data, jc.Structure.unique(3, 2, 1, 0))


def test_eager_identification_compiles_once_per_shape(paper_ident, caplog):
    # `identify`, `evaluate_model` and the design are called eagerly in scripts and
    # notebooks: each runs as one compiled program, so a second call on new data of
    # the same shapes compiles nothing (before, every call compiled dozens of small
    # programs: 6.5 s for the paper's identification).
    data = paper_ident["table3"].dataset
    other = jc.Dataset(data.states * 1.01, data.inputs, data.dt)
    structure = jc.Structure.paper()

    def run(d):
        model, _ = jc.identify(d, structure, checkpoints=(1000, 2500))
        fit = jc.evaluate_model(model, d)
        gains = jc.kronecker_gains(model, jnp.zeros((2, 4), d.states.dtype), 2)
        return jax.block_until_ready((model, fit, gains))

    run(data)
    caplog.clear()
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        run(other)
    compiles = [r.getMessage() for r in caplog.records if "compil" in r.getMessage()]
    assert compiles == []


def test_structure_methods_stay_plain_under_jax_jit():
    # The compiled programs are module functions: the bound methods still hash, so
    # `jax.jit(structure.method)` works, and they keep their own docstrings.
    s = jc.Structure.paper()
    theta = jnp.arange(19 * 4, dtype=jnp.float64).reshape(19, 4) / 100
    model = jax.jit(s.to_model)(theta)
    np.testing.assert_array_equal(jax.jit(s.from_model)(model), theta)
    x, u = jnp.ones((11, 4)), jnp.ones((10, 2))
    np.testing.assert_array_equal(jax.jit(s.regressors)(x, u), s.regressors(x, u))
    assert s.regressors.__doc__.startswith("Regressors of a dataset")
