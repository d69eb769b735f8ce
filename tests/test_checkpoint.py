"""Resumable runs: `tune_qr(..., checkpoint_dir=)` and `sweep(..., checkpoint_dir=)`
killed by SIGKILL mid-run and started again end with the uninterrupted result,
bitwise (the three runs of each test share a compilation cache, as the CLI's runs
do; a resumed run compiles nothing new); checkpoints of other arguments are
refused. Also the compilation cache switch and the fingerprint."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxcmsd as jc
from jaxcmsd import paper
from jaxcmsd._cache import CALLBACK_KEY_SUFFIX
from jaxcmsd._checkpoint import fingerprint

# One script for every process of the kill-and-resume tests: a tuning on the Table
# III model (a model plant: cheap to compile) over many short iterations, and a
# sweep in many small blocks, so that a kill lands mid-run.
_SCRIPT = (
    textwrap.dedent(
        """
    import sys
    import jax, jax.numpy as jnp, numpy as np, optax
    jax.config.update("jax_enable_x64", True)
    import jaxcmsd as jc
    from jaxcmsd import paper
    what, directory, out = sys.argv[1:4]
    # The compilation cache, as the CLI has it: the killed and the resumed runs load
    # the programs the uninterrupted one compiled (those with run-time checks too).
    jc.enable_compilation_cache(min_compile_seconds=0)
    a1, a2, b0 = paper.table3_matrices(3000)
    model = jc.PolynomialModel([a1, a2], [b0])
    objective = jc.settling_cost(paper.TE)
    if what == "tune":
        design = jc.LQRDesign(model, 2, u_max=5.0)
        sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(0), 12), model)
        r = jc.tune_qr(design, objective, jc.DiagonalWeights.paper(),
                       optax.adam(0.02), sc[:8], sc[8:], n_steps=40,
                       iterations=ITERATIONS, progress=False,
                       checkpoint_dir=directory)
        np.savez(out, loss=r.history.loss, test=r.history.test_loss, Q=r.Q, R=r.R,
                 K=r.history.K, best=r.best_iteration)
    elif what == "stream":
        import json
        ctrl = jc.LinearController(jnp.asarray(paper.K1), 5.0)
        key = jax.random.key(5)
        def sample(idx):
            x0 = jax.vmap(lambda i: jax.random.uniform(
                jax.random.fold_in(key, i), (4,), minval=-20.0, maxval=20.0))(idx)
            return jc.Scenarios(x0, model)
        s = jc.stream_sweep(ctrl, sample, 40000, 60, objective=objective,
                            chunk_size=64, chunks_per_block=2, progress=False,
                            checkpoint_dir=directory)
        with open(out, "w") as f:
            json.dump(s.to_json(), f)
    else:
        ctrl = jc.LinearController(jnp.asarray(paper.K1), 5.0)
        sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(3), RUNS), model)
        r = jc.sweep(ctrl, sc, 60, objective=objective, chunk_size=8,
                     checkpoint_dir=directory, checkpoint_every=2)
        np.savez(out, cost=r.cost, value=r.value, status=r.status,
                 final=r.final_states)
    print("DONE")
    """
    )
    .replace("ITERATIONS", "120")
    .replace("RUNS", "4003")
)


def _cache_entries(tmp_path) -> set:
    cache = tmp_path / "jax"
    return {p.name for p in cache.iterdir()} if cache.exists() else set()


def _run(tmp_path, what, directory, out, kill_when=None, cached=False):
    """Run the script; with `kill_when(directory)`, SIGKILL it as soon as that is
    true and return whether it was still running then. `cached`: the run must find
    every program in the compilation cache (it adds no entry)."""
    before = _cache_entries(tmp_path)
    # One compilation cache per test, shared by its three runs.
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXCMSD_CACHE_DIR=str(tmp_path / "jax"))
    proc = subprocess.Popen(
        [sys.executable, "-c", _SCRIPT, what, str(directory), str(out)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    if kill_when is None:
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr[-4000:]
        assert "DONE" in stdout
        if cached:
            assert before and _cache_entries(tmp_path) == before
        return None
    deadline = time.monotonic() + 600
    while not kill_when(directory):
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    running = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL or not running
    return running


def _progress(directory, record, key):
    """`key` of a checkpoint record's metadata (0 before the first write; records
    are never half written: atomic rename)."""
    path = directory / f"{record}.npz"
    if not path.exists():
        return 0
    return jc.io.load_npz(path)[1]["meta"]["meta"][key]


def _tune_next(directory):
    return _progress(directory, "tune_qr", "next")


@pytest.mark.slow
def test_tune_qr_killed_and_resumed_equals_uninterrupted(tmp_path):
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    _run(tmp_path, "tune", ref, tmp_path / "ref.npz")
    # Killed once it has written a few iterations, then started again.
    running = _run(tmp_path, "tune", cut, tmp_path / "x.npz",
                   kill_when=lambda d: _tune_next(d) >= 5)  # fmt: skip
    assert running
    stopped_at = _tune_next(cut)
    assert 5 <= stopped_at < 121, stopped_at
    # Every program found in the cache: the restored state is uncommitted as the
    # first run's was (a committed array lowers to a different program).
    _run(tmp_path, "tune", cut, tmp_path / "cut.npz", cached=True)
    a, b = np.load(tmp_path / "ref.npz"), np.load(tmp_path / "cut.npz")
    assert len(a["loss"]) == 121
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bitwise


@pytest.mark.slow
def test_sweep_killed_and_resumed_equals_uninterrupted(tmp_path):
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    _run(tmp_path, "sweep", ref, tmp_path / "ref.npz")
    blocks = lambda d: len(list(d.glob("block-*.npz"))) if d.exists() else 0  # noqa: E731
    running = _run(tmp_path, "sweep", cut, tmp_path / "x.npz",
                   kill_when=lambda d: blocks(d) >= 3)  # fmt: skip
    assert running
    assert 3 <= blocks(cut) < blocks(ref), (blocks(cut), blocks(ref))
    _run(tmp_path, "sweep", cut, tmp_path / "cut.npz", cached=True)
    a, b = np.load(tmp_path / "ref.npz"), np.load(tmp_path / "cut.npz")
    assert a["cost"].shape == (4003,)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bitwise


def _stream_blocks(directory):
    return _progress(directory, "stream", "blocks")


@pytest.mark.slow
def test_stream_sweep_killed_and_resumed_equals_uninterrupted(tmp_path):
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    _run(tmp_path, "stream", ref, tmp_path / "ref.json")
    running = _run(tmp_path, "stream", cut, tmp_path / "x.json",
                   kill_when=lambda d: _stream_blocks(d) >= 5)  # fmt: skip
    assert running
    assert 5 <= _stream_blocks(cut) < 313
    _run(tmp_path, "stream", cut, tmp_path / "cut.json", cached=True)
    a = json.loads((tmp_path / "ref.json").read_text())
    b = json.loads((tmp_path / "cut.json").read_text())
    assert a["n"] == 40000 and a["blocks"] == 313
    assert a == b  # every number, to the last bit


@pytest.fixture(scope="module")
def small():
    a1, a2, b0 = paper.table3_matrices(3000)
    model = jc.PolynomialModel([a1, a2], [b0])
    sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(0), 6), model)
    return model, sc


def test_checkpoints_of_other_arguments_are_refused(tmp_path, small):
    model, sc = small
    design = jc.LQRDesign(model, 1, u_max=5.0)
    obj = jc.settling_cost(paper.TE)
    kw = dict(n_steps=20, iterations=1, progress=False, checkpoint_dir=tmp_path / "t")
    r = jc.tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1), sc, **kw)
    # The same arguments: the finished result, from the checkpoint.
    again = jc.tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1), sc,
                       **kw)  # fmt: skip
    np.testing.assert_array_equal(r.history.loss, again.history.loss)
    with pytest.raises(ValueError, match="other arguments"):
        jc.tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.2), sc, **kw)
    with pytest.raises(ValueError, match="other arguments"):
        jc.tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1), sc[:5],
                   **kw)  # fmt: skip
    ctrl = jc.LinearController(jnp.asarray(paper.K1), 5.0)
    s = jc.sweep(ctrl, sc, 20, chunk_size=2, checkpoint_dir=tmp_path / "s")
    plain = jc.sweep(ctrl, sc, 20, chunk_size=2)
    np.testing.assert_allclose(s.cost, plain.cost, rtol=1e-12)
    np.testing.assert_array_equal(s.status, plain.status)
    with pytest.raises(ValueError, match="other arguments"):
        jc.sweep(ctrl, sc, 21, chunk_size=2, checkpoint_dir=tmp_path / "s")
    # A tune_qr checkpoint is not a sweep's.
    shutil.copy(tmp_path / "t" / "tune_qr.npz", tmp_path / "s" / "block-000000.npz")
    with pytest.raises(ValueError, match="not a sweep checkpoint"):
        jc.sweep(ctrl, sc, 20, chunk_size=2, checkpoint_dir=tmp_path / "s")
    with pytest.raises(ValueError, match="checkpoint_every"):
        jc.sweep(ctrl, sc, 20, checkpoint_dir=tmp_path / "s2", checkpoint_every=0)


def test_fingerprint_sees_values_shapes_and_optimizer_hyperparameters():
    a = jnp.arange(3.0)
    assert fingerprint(a) == fingerprint(jnp.arange(3.0))
    assert fingerprint(a) != fingerprint(a.at[2].add(1e-12))
    assert fingerprint(a) != fingerprint(a.reshape(3, 1))
    assert fingerprint(a) != fingerprint(a.astype(jnp.float32))
    assert fingerprint(optax.adam(0.1)) == fingerprint(optax.adam(0.1))
    assert fingerprint(optax.adam(0.1)) != fingerprint(optax.adam(0.2))
    assert fingerprint(optax.adam(0.1)) != fingerprint(optax.sgd(0.1))
    assert fingerprint(1, "x") != fingerprint(1.0, "x")


def test_compilation_cache_switch(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCMSD_CACHE_DIR", "off")
    assert jc.compilation_cache_dir() is None
    monkeypatch.setenv("JAXCMSD_CACHE_DIR", str(tmp_path / "c"))
    assert jc.compilation_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("JAXCMSD_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jc.compilation_cache_dir() == tmp_path / "xdg" / "jaxcmsd" / "jax"
    with pytest.raises(ValueError, match="max_bytes"):
        jc.enable_compilation_cache(tmp_path, max_bytes=0)


_CACHE_SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp
    import jaxcmsd as jc
    print("CACHE", jc.enable_compilation_cache(min_compile_seconds=0))
    f = jax.jit(lambda x: jnp.linalg.matrix_power(x, 7) @ jnp.linalg.inv(x + 3.0))
    print(float(f(jnp.eye(40)).sum()))
    """
)


@pytest.mark.slow
def test_compilation_cache_is_shared_by_concurrent_processes(tmp_path):
    """Two processes at once on one cache directory, then a third that finds the
    entry; `off` writes nothing."""
    cache = tmp_path / "cache"
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXCMSD_CACHE_DIR=str(cache))
    procs = [
        subprocess.Popen([sys.executable, "-c", _CACHE_SCRIPT], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]  # fmt: skip
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
        assert f"CACHE {cache}" in out
    entries = sorted(cache.glob("*-cache"))
    assert entries, list(cache.iterdir())
    third = subprocess.run([sys.executable, "-c", _CACHE_SCRIPT], env=env,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert third.returncode == 0, third.stderr[-3000:]
    assert sorted(cache.glob("*-cache")) == entries  # found, nothing new
    off = dict(env, JAXCMSD_CACHE_DIR="off")
    none = subprocess.run([sys.executable, "-c", _CACHE_SCRIPT], env=off,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert none.returncode == 0 and "CACHE None" in none.stdout


_CALLBACK_SCRIPT = textwrap.dedent(
    """
    import logging, os, sys
    import equinox as eqx, jax, jax.numpy as jnp
    import jaxcmsd as jc
    if sys.argv[1] == "jaxcmsd":
        jc.enable_compilation_cache(min_compile_seconds=0)
    else:  # JAX's own cache on the same directory, without jaxcmsd's extension
        jax.config.update("jax_compilation_cache_dir", os.environ["JAXCMSD_CACHE_DIR"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    print("CALLBACKS", jc.compilation_cache_callbacks())
    hits = []  # JAX logs each persistent-cache hit with the program's name

    class Hits(logging.Handler):
        def emit(self, record):
            if "cache hit for 'jit_checked'" in record.getMessage():
                hits.append(record)

    compiler_log = logging.getLogger("jax._src.compiler")
    compiler_log.setLevel(logging.DEBUG)
    compiler_log.addHandler(Hits())

    @eqx.filter_jit
    def checked(x):
        y = eqx.error_if(jnp.sin(x) * 2.0, x < 0, "x must be >= 0")
        return eqx.error_if(y + 1.0, x > 100, "x must be <= 100")

    print("VALUE", float(checked(jnp.asarray([1.0, 2.0])).sum()), "HITS", len(hits))
    for bad in ([-1.0, 2.0], [1.0, 200.0]):
        try:
            checked(jnp.asarray(bad))
            print("NO ERROR")
        except Exception as e:
            line = [t for t in str(e).splitlines() if t.startswith("equinox.")]
            print("RAISED", line[0] if line else str(e)[-200:])
    """
)


def _run_callback_script(mode, cache, **env):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXCMSD_CACHE_DIR=str(cache), **env)
    done = subprocess.run([sys.executable, "-c", _CALLBACK_SCRIPT, mode], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    assert lines[-2:] == [
        "RAISED equinox.EquinoxRuntimeError: x must be >= 0",
        "RAISED equinox.EquinoxRuntimeError: x must be <= 100",
    ], done.stdout
    value = [t for t in lines if t.startswith("VALUE")][0].split()
    assert float(value[1]) == pytest.approx(2 + 2 * (np.sin(1.0) + np.sin(2.0)))
    return lines[0], int(value[3])


def test_programs_with_run_time_checks_are_cached_and_keep_their_errors(tmp_path):
    """JAX never stores a program with host callbacks (every `eqx.error_if` is one);
    jaxcmsd's cache does, under its own key suffix, and loads it with this run's
    callbacks: the second process finds the program and still raises the right
    message for each check. JAX's own cache on the same directory does not see
    those entries; ``JAXCMSD_CACHE_CALLBACKS=off`` stores none."""
    cache = tmp_path / "cache"
    assert _run_callback_script("jaxcmsd", cache) == ("CALLBACKS True", 0)
    stored = sorted(p.name for p in cache.glob("jit_checked-*-cache"))
    assert len(stored) == 1 and stored[0].endswith(
        CALLBACK_KEY_SUFFIX + "-cache"
    ), stored
    assert _run_callback_script("jaxcmsd", cache) == ("CALLBACKS True", 1)
    assert _run_callback_script("jax", cache) == ("CALLBACKS False", 0)
    assert sorted(p.name for p in cache.glob("jit_checked-*-cache")) == stored
    off = tmp_path / "off"
    line = _run_callback_script("jaxcmsd", off, JAXCMSD_CACHE_CALLBACKS="off")
    assert line == ("CALLBACKS False", 0)
    assert not list(off.glob("jit_checked-*"))


def test_callback_caching_checks_the_jax_it_was_written_for():
    """The extension wraps three private JAX functions; it installs only on the
    signatures it was written for (this JAX's), and otherwise leaves JAX alone."""
    from types import SimpleNamespace

    from jax._src import compilation_cache, compiler

    from jaxcmsd._cache import _as_written_for

    assert _as_written_for(compiler, compilation_cache)
    assert not _as_written_for(None, None)
    changed = SimpleNamespace(**vars(compilation_cache))
    changed.get_executable_and_time = lambda cache_key, backend: None
    assert not _as_written_for(compiler, changed)
    missing = SimpleNamespace(**vars(compiler))
    del missing._cache_write
    assert not _as_written_for(missing, compilation_cache)


def test_faster_cpu_compiles_adds_its_flag_before_the_backends_start_only():
    """In a new process the flag lands in XLA_FLAGS before JAX starts (XLA reads it:
    it aborts the process on a flag it does not know) and programs compute as
    before; once the backends run, it is too late, and a warning says so."""
    script = textwrap.dedent(
        """
        import os, warnings
        import jax, jax.numpy as jnp
        import jaxcmsd as jc
        added = jc.faster_cpu_compiles()
        print(repr(added), repr(os.environ["XLA_FLAGS"]))
        x = jnp.linspace(0.0, 1.0, 7)
        print(float(jax.jit(lambda x: (jnp.sin(x) * jnp.exp(-x)).sum())(x)))
        os.environ["XLA_FLAGS"] = ""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            print(repr(jc.faster_cpu_compiles()), repr(os.environ["XLA_FLAGS"]))
        print(str(caught[0].message))
        """
    )
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("XLA_FLAGS", "JAXCMSD_FAST_COMPILE")
    }
    out = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    flags = jc._cache.FAST_CPU_COMPILE_FLAGS
    assert lines[0] == f"{flags!r} {' '.join(flags)!r}"
    x = np.linspace(0.0, 1.0, 7)
    np.testing.assert_allclose(float(lines[1]), (np.sin(x) * np.exp(-x)).sum(), 1e-6)
    assert lines[2] == "() ''"
    assert "backends have already started" in lines[3]


@pytest.mark.parametrize("case", ["caller's flag", "off", "other jaxlib"])
def test_faster_cpu_compiles_leaves_the_caller_and_other_releases_alone(
    case, monkeypatch
):
    """The caller's own setting of the flag wins; JAXCMSD_FAST_COMPILE=off and a
    jaxlib release the flag was not checked on add nothing, silently."""
    import warnings

    own = "--xla_force_host_platform_device_count=1 --xla_cpu_use_fusion_emitters=true"
    monkeypatch.setenv("XLA_FLAGS", own if case == "caller's flag" else "")
    if case == "off":
        monkeypatch.setenv("JAXCMSD_FAST_COMPILE", "off")
    if case == "other jaxlib":
        monkeypatch.setattr(jc._cache, "_FAST_COMPILE_JAXLIB", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert jc.faster_cpu_compiles() == ()
    assert caught == []  # refused before it asks the (running) backends
    assert os.environ["XLA_FLAGS"] == (own if case == "caller's flag" else "")


def test_fingerprint_is_the_same_in_every_process_and_sees_code_and_globals(tmp_path):
    """A static function (an ODESystem's field) prints with its memory address:
    the fingerprint must not depend on it, or no run could resume."""
    script = textwrap.dedent(
        """
        import jaxcmsd as jc
        from jaxcmsd._checkpoint import fingerprint
        def f(t, x, u, p):
            return -x + u
        print(fingerprint(jc.ODESystem(f, 1, 1, {})))
        """
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    outs = {
        subprocess.run(
            [sys.executable, "-c", script],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        ).stdout.strip()  # fmt: skip
        for _ in range(2)
    }
    assert len(outs) == 1 and len(next(iter(outs))) == 64, outs
    # Bytecode, and module-level values a function reads.
    assert fingerprint(lambda x: x**2) != fingerprint(lambda x: x**3)
    g1, g2 = {"K": 1}, {"K": 2}
    exec("def f(x):\n    return x + K", g1)
    exec("def f(x):\n    return x + K", g2)
    assert fingerprint(g1["f"]) != fingerprint(g2["f"])
    # A deeply nested optax chain still sees its learning rate.

    def deep(lr):
        sched = optax.join_schedules(
            [optax.constant_schedule(lr), optax.cosine_decay_schedule(lr, 10)], [5]
        )
        inner = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(sched))
        return optax.chain(optax.clip(1.0), optax.apply_if_finite(inner, 3))

    assert fingerprint(deep(0.1)) != fingerprint(deep(0.2))
    assert fingerprint(deep(0.1)) == fingerprint(deep(0.1))


def test_enabling_the_cache_after_a_compile_warns():
    script = textwrap.dedent(
        """
        import warnings, jax, jax.numpy as jnp
        jax.jit(lambda x: x + 1)(jnp.ones(2))
        import jaxcmsd as jc
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            jc.enable_compilation_cache(DIR)
        print("WARNED" if any("first compile" in str(x.message) for x in w) else "NO")
        """
    )
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        code = script.replace("DIR", repr(d))
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True,
            timeout=120,
        )  # fmt: skip
    assert "WARNED" in out.stdout, out.stderr[-2000:]
