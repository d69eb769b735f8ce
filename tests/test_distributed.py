"""Multi-process runs: `sweep`, `region_of_attraction` and `tune_qr` in a program
started as two processes joined by `jax.distributed.initialize()` (two local CPU
processes, coordinator on 127.0.0.1, one CPU device each, Gloo collectives) give
the single-process results."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

# The user's script, unchanged between one process and several: only the
# `jax.distributed.initialize` line at the top differs.
_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax
    pid, n, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
    jax.config.update("jax_enable_x64", True)
    if n > 1:
        jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=n,
                                   process_id=pid)
    import jax.numpy as jnp, numpy as np, optax
    import jaxcmsd as jc
    from jaxcmsd import paper
    assert jax.process_count() == n and len(jax.devices()) == n
    a1, a2, b0 = paper.table3_matrices(3000)
    model = jc.PolynomialModel([a1, a2], [b0])
    ctrl = jc.LinearController(jnp.asarray(paper.K1), 5.0)
    # Every process builds the same scenarios (the same key).
    sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(3), 37), model)
    obj = jc.settling_cost(paper.TE)
    r = jc.sweep(ctrl, sc, 60, chunk_size=4, objective=obj)
    roa = jc.region_of_attraction(ctrl, model, 60, extent=1.5, n_grid=7,
                                  coords=(0, 2))
    design = jc.LQRDesign(model, 2, u_max=5.0)
    # 7 and 5 states: sizes the two devices do not divide.
    t = jc.tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.05),
                   sc[:7], sc[7:12], n_steps=40, iterations=3, progress=False)
    # The results are replicated: every process reads them whole.
    np.savez(out, cost=np.asarray(r.cost), value=np.asarray(r.value),
             status=np.asarray(r.status), roa=np.asarray(roa.status),
             loss=t.history.loss, test=t.history.test_loss, Q=t.Q, R=t.R)
    print("OK", pid)
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # One CPU device per process: no device count from the caller (the suite's
    # other XLA flags, `jaxcmsd.faster_cpu_compiles`'s, stay).
    env["XLA_FLAGS"] = " ".join(
        flag
        for flag in env.get("XLA_FLAGS", "").split()
        if not flag.startswith("--xla_force_host_platform_device_count")
    )
    port = str(_free_port())

    def start(pid, n, out):
        return subprocess.Popen(
            [sys.executable, "-c", _SCRIPT, str(pid), str(n), port, str(out)],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip

    procs = [start(i, 2, tmp_path / f"p{i}.npz") for i in range(2)]
    try:
        outs = [p.communicate(timeout=600) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for i, (p, (out, err)) in enumerate(zip(procs, outs)):
        assert p.returncode == 0, err[-4000:]
        assert f"OK {i}" in out
    single = start(0, 1, tmp_path / "one.npz")
    out, err = single.communicate(timeout=600)
    assert single.returncode == 0, err[-4000:]
    one = np.load(tmp_path / "one.npz")
    for i in range(2):
        two = np.load(tmp_path / f"p{i}.npz")
        for k in one.files:
            if one[k].dtype.kind == "f":
                np.testing.assert_allclose(two[k], one[k], rtol=1e-12, err_msg=k)
            else:
                np.testing.assert_array_equal(two[k], one[k], err_msg=k)
