"""Kronecker gains (eq. (20), ERRATA note 2), controllers, and closed-loop rollouts on
a polynomial model and on the true plant, against NumPy/SciPy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import kron_power_numpy, scipy_closed_loop

import jaxcmsd as jc
from jaxcmsd import paper

N, M = 4, 2


def _random_model(seed, degree_a=3, degree_b=2, scale=0.1, diag=1.0):
    rng = np.random.default_rng(seed)
    a = [scale * rng.normal(size=(N, N**i)) for i in range(1, degree_a + 1)]
    a[0] = diag * np.eye(N) + 0.05 * rng.normal(size=(N, N))
    b = [scale * rng.normal(size=(N, M * N**i)) for i in range(degree_b + 1)]
    b[0] = rng.normal(size=(N, M))
    return jc.PolynomialModel(a, b)


def _gains_numpy(model, k1, degree):
    """Corrected eq. (20) written out with NumPy's pinv and kron."""
    a = [np.asarray(x) for x in model.A]
    b = [np.asarray(x) for x in model.B]
    pinv = np.linalg.pinv(b[0])
    gains = [np.asarray(k1)]
    for p in range(2, degree + 1):
        c = a[p - 1].copy() if p <= len(a) else np.zeros((N, N**p))
        for i in range(1, min(p, len(b))):
            c -= b[i] @ np.kron(gains[p - i - 1], np.eye(N**i))
        gains.append(pinv @ c)
    return gains


def test_kronecker_gains_match_numpy_and_cancel_the_range_of_b0():
    model = _random_model(0)
    k1 = np.random.default_rng(1).normal(size=(M, N))
    gains = jc.kronecker_gains(model, k1, 3)
    assert [g.shape for g in gains] == [(M, N), (M, N**2), (M, N**3)]
    for ours, ref in zip(gains, _gains_numpy(model, k1, 3)):
        np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-12)
    coeffs = jc.closed_loop_coefficients(model, gains)
    b0 = np.asarray(model.B[0])
    np.testing.assert_allclose(coeffs[0], model.A[0] - b0 @ k1, atol=1e-14)
    # The defining property: the part of C_p (2 <= p <= r) in the range of B0 vanishes.
    for p in (2, 3):
        np.testing.assert_allclose(b0.T @ np.asarray(coeffs[p - 1]), 0, atol=1e-12)
    # And not for p > r, where no gain acts (so the check has teeth).
    assert np.abs(b0.T @ np.asarray(coeffs[3])).max() > 1e-3


def test_closed_loop_map_equals_the_sum_of_c_p_x_p():
    model = _random_model(2)
    k1 = np.random.default_rng(3).normal(size=(M, N))
    gains = jc.kronecker_gains(model, k1, 3)
    controller = jc.PolynomialController(gains)
    coeffs = jc.closed_loop_coefficients(model, gains)
    assert len(coeffs) == 5  # B_2 (x) K_3 reaches degree 5
    for x in np.random.default_rng(4).normal(size=(5, N)):
        direct = model.step(x, controller(x))
        expanded = sum(
            np.asarray(c) @ kron_power_numpy(x, p) for p, c in enumerate(coeffs, 1)
        )
        np.testing.assert_allclose(direct, expanded, rtol=1e-11, atol=1e-12)


def test_gains_jit_vmap_grad():
    model = _random_model(5, degree_a=2, degree_b=1)
    k1 = jnp.asarray(np.random.default_rng(6).normal(size=(M, N)))
    f = jax.jit(lambda k: jc.kronecker_gains(model, k, 2)[1])
    np.testing.assert_allclose(f(k1), jc.kronecker_gains(model, k1, 2)[1])
    batch = jax.vmap(f)(jnp.stack([k1, 2 * k1]))
    np.testing.assert_allclose(batch[1], f(2 * k1), rtol=1e-12)

    def loss(model):
        return jnp.sum(jnp.sin(jc.kronecker_gains(model, k1, 2)[1]))

    g = jax.grad(loss)(model)
    eps = 1e-6
    for idx in [(0, 1), (2, 1), (3, 0)]:
        bump = np.zeros((N, M))
        bump[idx] = eps
        plus = jc.PolynomialModel(model.A, (model.B[0] + bump, model.B[1]))
        minus = jc.PolynomialModel(model.A, (model.B[0] - bump, model.B[1]))
        fd = (loss(plus) - loss(minus)) / (2 * eps)
        np.testing.assert_allclose(g.B[0][idx], fd, rtol=1e-6, atol=1e-9)


def test_controllers_saturate_and_check_shapes():
    k = np.arange(8.0).reshape(2, 4)
    x = np.array([1.0, -1.0, 2.0, 0.5])
    np.testing.assert_allclose(jc.LinearController(k)(x), -k @ x)
    np.testing.assert_allclose(jc.LinearController(k, u_max=1.0)(x), [-1.0, -1.0])
    sat = jc.LinearController(k, u_max=jnp.array([10.0, 3.0]))(x)
    np.testing.assert_allclose(sat, np.clip(-k @ x, [-10, -3], [10, 3]))
    with pytest.raises(ValueError, match="K_2 must have shape"):
        jc.PolynomialController((k, np.zeros((2, 4))))
    with pytest.raises(ValueError, match="u_max must be"):
        jc.LinearController(k, u_max=np.ones(3))
    with pytest.raises(ValueError, match="K1 must have shape"):
        jc.kronecker_gains(_random_model(0), np.zeros((4, 2)), 2)
    with pytest.raises(ValueError, match="degree must be"):
        jc.kronecker_gains(_random_model(0), np.zeros((2, 4)), 0)


def test_model_rollout_matches_a_numpy_loop_and_flags_divergence():
    model = _random_model(7, degree_a=2, degree_b=1, scale=0.02, diag=0.8)
    k1 = 0.1 * np.random.default_rng(8).normal(size=(2, 4))
    controller = jc.PolynomialController(jc.kronecker_gains(model, k1, 2), u_max=5.0)
    x0 = np.array([0.3, 0.0, -0.2, 0.1])
    out = jc.rollout_model(model, controller, x0, 50, tol=1e9)
    a = [np.asarray(m) for m in model.A]
    b = [np.asarray(m) for m in model.B]
    gains = [np.asarray(k) for k in controller.gains]
    xs, us = [x0], []
    for _ in range(50):
        x = xs[-1]
        # Eq. (12) and eq. (1)-(3) written out with NumPy's kron.
        u = -sum(k @ kron_power_numpy(x, j) for j, k in enumerate(gains, 1))
        u = np.clip(u, -5, 5)
        y = sum(m @ kron_power_numpy(x, i) for i, m in enumerate(a, 1))
        y = y + sum(m @ np.kron(u, kron_power_numpy(x, i)) for i, m in enumerate(b))
        xs.append(y)
        us.append(u)
    xs, us = np.array(xs), np.array(us)
    np.testing.assert_allclose(out.states, xs, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(out.inputs, us, rtol=1e-12, atol=1e-14)
    want = np.sum(xs[:-1] ** 2) + 0.01 * np.sum(us**2)
    np.testing.assert_allclose(out.cost, want, rtol=1e-12)
    assert jc.status_name(out.status) == "success"
    # A divergent member is flagged under vmap; the others are unaffected.
    unstable = jc.PolynomialModel((3 * np.eye(4),), (np.zeros((4, 2)),))
    batch = jax.vmap(
        lambda m: jc.rollout_model(m, jc.LinearController(np.zeros((2, 4))), x0, 40)
    )(
        jax.tree.map(
            lambda a, b: jnp.stack([a, b]),
            unstable,
            jc.PolynomialModel((0.5 * np.eye(4),), (np.zeros((4, 2)),)),
        )
    )
    assert list(jc.status_name(batch.status)) == ["escaped", "success"]
    assert np.all(np.isfinite(np.asarray(batch.states)))


@pytest.fixture(scope="module")
def paper_loop():
    params = jc.CMSDParams.paper("table3")
    f = jax.jit(
        lambda x0, k: jc.rollout_plant(
            params, jc.LinearController(k), x0, 3000, paper.TE
        )
    )
    return params, f


def test_printed_k1_stabilises_the_true_plant_as_errata_note_6(paper_loop):
    _, f = paper_loop
    out = f(jnp.asarray(jc.PAPER_X0), jnp.asarray(paper.K1))
    assert jc.status_name(out.status) == "success"
    np.testing.assert_allclose(out.cost, 55.08, atol=0.01)
    np.testing.assert_allclose(np.abs(out.inputs).max(0), [5.83, 1.51], atol=0.01)
    assert np.abs(np.asarray(out.states[-1])).max() < 1e-10


def test_plant_rollout_matches_scipy_sampled_data_loop():
    params = jc.CMSDParams.paper("table3")
    k = np.asarray(paper.K1)
    ctrl = jc.LinearController(k, u_max=4.0)
    x0 = np.array([1.2, 0.0, -0.8, 0.0])
    out = jc.rollout_plant(params, ctrl, x0, 150, paper.TE)
    xs, us = scipy_closed_loop(
        params, lambda x: np.clip(-k @ x, -4, 4), x0, 150, paper.TE
    )
    np.testing.assert_allclose(out.states, xs, atol=1e-8)
    np.testing.assert_allclose(out.inputs, us, atol=1e-8)
    assert np.abs(us).max() == pytest.approx(4.0)  # saturation is active


def test_plant_rollout_vmap_over_states_and_params_and_grad_wrt_gain():
    base = jc.CMSDParams.paper("table3")
    k = jnp.asarray(paper.K1)

    def run(params, x0, k):
        return jc.rollout_plant(params, jc.LinearController(k), x0, 60, paper.TE)

    x0s = jnp.array([[0.7, 0, 0.1, 0], [40.0, 0, 0, 0], [-1.0, 0, 0.5, 0]])
    batch = jax.jit(jax.vmap(run, in_axes=(None, 0, None)))(base, x0s, k)
    assert jc.status_name(batch.status)[1] == "escaped"
    single = run(base, x0s[2], k)
    np.testing.assert_allclose(batch.states[2], single.states, atol=1e-12)
    masses = jnp.array([0.8, 1.0, 1.2])
    stacked = jax.vmap(
        lambda s: jax.tree.map(
            lambda v: v * 1.0,
            base.__class__(
                m1=base.m1 * s,
                m2=base.m2,
                k1=base.k1,
                k2=base.k2,
                delta1=base.delta1,
                delta2=base.delta2,
                mu1=base.mu1,
                mu2=base.mu2,
            ),
        )
    )(masses)
    over_params = jax.jit(jax.vmap(run, in_axes=(0, None, None)))(stacked, x0s[0], k)
    assert over_params.cost.shape == (3,)
    assert len(set(np.round(np.asarray(over_params.cost), 8))) == 3

    def cost(k):
        return run(base, x0s[0], k).cost

    g = jax.grad(cost)(k)
    eps = 1e-6
    for idx in [(0, 0), (1, 2), (0, 3)]:
        e = jnp.zeros_like(k).at[idx].set(eps)
        fd = (cost(k + e) - cost(k - e)) / (2 * eps)
        np.testing.assert_allclose(g[idx], fd, rtol=1e-5)


def test_rollout_bad_arguments():
    params = jc.CMSDParams.paper("table3")
    ctrl = jc.LinearController(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="x0 must have shape"):
        jc.rollout_plant(params, ctrl, np.zeros(3), 10, 0.01)
    with pytest.raises(ValueError, match="n_steps must be"):
        jc.rollout_plant(params, ctrl, np.zeros(4), 0, 0.01)
    with pytest.raises(ValueError, match="Q must have shape"):
        jc.rollout_plant(params, ctrl, np.zeros(4), 10, 0.01, Q=np.eye(3))


def test_polynomial_closed_loop_batch_equals_vmapped_rollout_model():
    model = _random_model(9, degree_a=2, degree_b=1, scale=0.02, diag=0.8)
    k1 = 0.05 * np.random.default_rng(10).normal(size=(M, N))
    gains = jc.kronecker_gains(model, k1, 2)
    loop = jc.PolynomialClosedLoop.from_design(model, gains)
    assert loop.state_coefficients.shape == (N, 4 + 10 + 20)
    assert loop.input_coefficients.shape == (M, 4 + 10)
    x0s = np.random.default_rng(11).uniform(-0.5, 0.5, size=(7, N))
    x0s[2] = [1e4, 0, 0, 0]  # escapes
    q, r = np.diag([1.0, 2.0, 3.0, 4.0]), np.array([[0.1, 0.02], [0.02, 0.2]])
    fast = jax.jit(
        lambda x: loop.rollout_batch(x, 80, Q=q, R=r, tol=0.006, chunk_size=3)
    )(x0s)
    ref = jax.vmap(
        lambda x0: jc.rollout_model(
            model, jc.PolynomialController(gains), x0, 80, Q=q, R=r, tol=0.006
        )
    )(jnp.asarray(x0s))
    np.testing.assert_array_equal(fast.status, ref.status)
    assert jc.status_name(int(fast.status[2])) == "escaped"
    # Converged, not converged (final max |x| 7.1e-3 > tol) and escaped all occur.
    assert list(jc.status_name(fast.status)) == [
        "success",
        "not_converged",
        "escaped",
        "success",
        "success",
        "success",
        "success",
    ]
    np.testing.assert_allclose(fast.final_states, ref.states[:, -1], rtol=1e-10)
    np.testing.assert_allclose(fast.cost, ref.cost, rtol=1e-10)
    # One step, unbatched, is the same map.
    x = x0s[0]
    y, u = loop.step(jnp.asarray(x))
    np.testing.assert_allclose(y, model.step(x, jc.PolynomialController(gains)(x)))
    np.testing.assert_allclose(u, jc.PolynomialController(gains)(x))
    with pytest.raises(ValueError, match="x0s must have shape"):
        loop.rollout_batch(np.zeros((3, 5)), 10)


def test_rollout_model_gradient_matches_finite_differences():
    model = _random_model(12, degree_a=2, degree_b=1, scale=0.02, diag=0.8)
    x0 = jnp.array([0.3, 0.0, -0.2, 0.1])
    k1 = jnp.asarray(0.1 * np.random.default_rng(13).normal(size=(2, 4)))

    def cost(k):
        gains = jc.kronecker_gains(model, k, 2)
        return jc.rollout_model(model, jc.PolynomialController(gains), x0, 40).cost

    g = jax.grad(cost)(k1)
    eps = 1e-6
    for idx in [(0, 0), (1, 3)]:
        e = jnp.zeros_like(k1).at[idx].set(eps)
        fd = (cost(k1 + e) - cost(k1 - e)) / (2 * eps)
        np.testing.assert_allclose(g[idx], fd, rtol=1e-6)


def test_nonfinite_controller_output_is_flagged_not_propagated():
    model = _random_model(14, degree_a=1, degree_b=0, diag=0.5)
    params = jc.CMSDParams.paper("table3")

    def nan_after_half_a_metre(x):
        return jnp.where(jnp.abs(x[0]) < 0.5, -0.1 * x[:2], jnp.nan)

    x0 = jnp.array([0.9, 0.0, 0.0, 0.0])
    for out in (
        jc.rollout_model(model, nan_after_half_a_metre, x0, 20),
        jc.rollout_plant(params, nan_after_half_a_metre, x0, 20, 0.01),
    ):
        assert jc.status_name(out.status) == "nonfinite"
        for leaf in (out.states, out.inputs, out.cost):
            assert np.all(np.isfinite(np.asarray(leaf)))


def test_controller_shape_and_u_max_are_checked():
    params = jc.CMSDParams.paper("table3")
    with pytest.raises(ValueError, match=r"controller must return shape \(2,\)"):
        jc.rollout_plant(
            params, jc.LinearController(np.zeros((3, 4))), np.zeros(4), 5, 0.01
        )
    with pytest.raises(ValueError, match="cannot be evaluated"):
        jc.rollout_plant(
            params, jc.LinearController(np.zeros((2, 5))), np.zeros(4), 5, 0.01
        )
    with pytest.raises(ValueError, match="u_max must be >= 0"):
        jc.LinearController(np.zeros((2, 4)), u_max=-1.0)


class _Integrating(jc.AbstractDynamicController):
    """A controller with memory, made wrong on request: its input of the wrong
    size, its state changing shape, or a step that cannot run on the state."""

    n_states: int = 4
    n_inputs: int = 2
    fault: str = ""

    def init(self, dtype):
        return jnp.zeros(2, dtype)

    def step(self, k, x, state):
        state = state + x[:2]
        u = -0.1 * state
        if self.fault == "input":
            u = jnp.concatenate([u, u])
        elif self.fault == "state":
            state = jnp.concatenate([state, state])
        elif self.fault == "step":
            u = u @ jnp.ones((3, 2))
        return u, state, None


@pytest.mark.parametrize(
    "fault, message",
    [
        ("input", r"the controller's step must return shape \(2,\) for a state of "
                  r"shape \(4,\); it returns \(4,\)"),
        ("state", r"_Integrating.step must return a state of the structure, shapes "
                  r"and dtypes that _Integrating.init\(float"),
        ("step", r"the controller's step cannot be evaluated on a state of shape "
                 r"\(4,\)"),
    ],
)  # fmt: skip
def test_a_dynamic_controllers_step_is_checked_before_the_run(fault, message):
    params = jc.CMSDParams.paper("table3")
    jc.rollout_plant(params, _Integrating(), np.zeros(4), 3, 0.01)  # the sound one
    with pytest.raises(ValueError, match=message):
        jc.rollout_plant(params, _Integrating(fault=fault), np.zeros(4), 3, 0.01)


def test_pseudo_inverse_keeps_accuracy_on_an_ill_conditioned_b0():
    from jaxcmsd._gains import _input_pinv

    rng = np.random.default_rng(15)
    u, _, vt = np.linalg.svd(rng.normal(size=(4, 2)), full_matrices=False)
    b0 = u @ np.diag([1.0, 1e-6]) @ vt  # condition number 1e6
    ref = np.linalg.pinv(b0)
    err = np.abs(np.asarray(_input_pinv(jnp.asarray(b0))) - ref).max()
    # Normal equations would lose cond^2 eps ~ 1e-4 relative; QR loses cond eps.
    assert err / np.abs(ref).max() < 1e-9


def test_printed_k1_region_of_attraction_matches_the_independent_check():
    # docs/ERRATA.md: the printed K1 alone stabilises about 96 % of [-4, 4]^2 (Table
    # III convention, converged = max |x| < 1e-3 at t = 30 s).
    study = paper.region_of_attraction(
        {"printed K1": jc.LinearController(paper.K1)}, 21, 4.0, 3000, jnp.float64
    )
    assert 0.93 <= study.rows[0].fraction <= 0.99


@pytest.fixture(scope="module")
def designs():
    data = jc.paper_experiment(convention="table3")
    experiment_model, _ = jc.identify(data, jc.Structure.paper())
    return paper.gains(
        experiment_model, paper.multisine_models(3000, jnp.float64), jnp.float64
    )


def test_printed_k1_with_our_k2_stabilises_the_true_plant(designs):
    g = designs
    runs = paper.paper_loop(paper.designs_for(g), 3000, jnp.float64).runs
    ours = runs["printed K1 + our K2"]
    assert ours.status == "success"
    assert abs(ours.cost - 55.08) < 0.05 and ours.final_max_abs_x < 1e-10
    # The K2 of the model identified on the paper's (not persistently exciting)
    # experiment is huge and does not stabilise it: the report's illustration.
    assert runs["printed K1 + K2 of the paper-experiment model"].status == "escaped"
    assert g.k2.range_of_b0_residual < 1e-12
    assert g.k2.paper_experiment_model.condition_number > 1e5
    assert g.k2.multisine_model.condition_number < 1e3


def test_vmapped_control_programs_contain_no_lapack_call():
    import re

    params = jc.CMSDParams.paper("table3")
    model = _random_model(16, degree_a=2, degree_b=1)
    loop = jc.PolynomialClosedLoop.from_design(
        model, jc.kronecker_gains(model, np.zeros((2, 4)), 2)
    )
    programs = [
        (
            jax.vmap(
                lambda x0: (
                    jc.rollout_plant(
                        params, jc.LinearController(paper.K1), x0, 3, 0.01
                    ).cost
                )
            ),
            jnp.zeros((2, 4)),
        ),
        (jax.vmap(lambda k: jc.kronecker_gains(model, k, 3)[2]), jnp.ones((2, 2, 4))),
        (lambda x: loop.rollout_batch(x, 3).cost, jnp.zeros((5, 4))),
    ]
    for fn, arg in programs:
        text = jax.jit(fn).lower(arg).compile().as_text()
        calls = set(re.findall(r'custom_call_target="([^"]+)"', text))
        assert not any("lapack" in c for c in calls), calls


def test_rollout_batch_gradient_equals_vmapped_rollout_model_gradient():
    model = _random_model(17, degree_a=2, degree_b=1, scale=0.02, diag=0.8)
    x0s = jnp.asarray(np.random.default_rng(18).uniform(-0.3, 0.3, size=(5, N)))
    k1 = jnp.asarray(0.1 * np.random.default_rng(19).normal(size=(M, N)))

    def fused(k):
        gains = jc.kronecker_gains(model, k, 2)
        loop = jc.PolynomialClosedLoop.from_design(model, gains)
        return jnp.sum(loop.rollout_batch(x0s, 30, chunk_size=2).cost)

    def generic(k):
        ctrl = jc.PolynomialController(jc.kronecker_gains(model, k, 2))
        run = jax.vmap(lambda x0: jc.rollout_model(model, ctrl, x0, 30).cost)
        return jnp.sum(run(x0s))

    np.testing.assert_allclose(fused(k1), generic(k1), rtol=1e-12)
    np.testing.assert_allclose(
        jax.grad(fused)(k1), jax.grad(generic)(k1), rtol=1e-9, atol=1e-10
    )


def test_reproduce_key_figures_are_unchanged(designs):
    # The main job's headline numbers (report.json: K1.max_abs_error_vs_paper,
    # closed_loop.runs["printed K1"].cost, region_of_attraction.rows[*].fraction),
    # recomputed through jaxcmsd.paper's public functions at the main job's sizes.
    a1, _, b0 = paper.table3_matrices(3000)
    k1 = jc.lqr_gain(a1, b0, np.asarray(paper.Q_PAPER), np.asarray(paper.R_PAPER))
    assert np.max(np.abs(np.asarray(k1) - paper.K1)) == pytest.approx(0.03380, abs=5e-5)
    controllers = paper.designs_for(designs)
    loop = paper.paper_loop(
        {"printed K1": controllers["printed K1"]}, 3000, jnp.float64
    )
    assert loop.runs["printed K1"].cost == pytest.approx(55.0800, abs=5e-4)
    chosen = ("printed K1", "degree-3 model: K1 + K2 + K3")
    roa = paper.region_of_attraction(
        {name: controllers[name] for name in chosen}, 41, 6.0, 3000, jnp.float64
    )
    fractions = {row.design: row.fraction for row in roa.rows}
    assert fractions["printed K1"] == pytest.approx(1283 / 1681, abs=1e-12)
    assert fractions["degree-3 model: K1 + K2 + K3"] == 1.0
