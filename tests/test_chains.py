"""`jaxcmsd reproduce`'s second process (`jaxcmsd.paper._chains`): the same results
as in this process, its messages forwarded, its errors raised here, its death a
clear error, a chain stopped when the other fails, and the two processes held on
disjoint halves of the CPUs while both run (the caller's affinities given back).

The chains below are module-level functions: the second process imports them by
name (this folder is on the import path it inherits)."""

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcmsd.paper._chains import Cancelled, CpuSplit, RemoteChain, Stages


@jax.jit
def _work(x):
    # Enough arithmetic that a different program or precision would show.
    return jnp.cumsum(jnp.sin(x) ** 3 + jnp.exp(-x) * jnp.cos(3 * x)) / 7


def chain_ok(stages, x):
    y = stages.run("work", _work, jnp.asarray(x))
    return {"y": np.asarray(y), "dtype": str(y.dtype)}


def chain_raises(stages):
    def bad():
        raise ValueError("bad stage value 3")

    stages.run("fine", lambda: 1)
    return stages.run("bad", bad)


def chain_dies(stages):
    stages.run("fine", lambda: 1)
    os._exit(7)


def chain_sleeps(stages):
    return stages.run("sleep", time.sleep, 600)


def _remote(target, *args):
    said = []
    stages = Stages(said.append)
    remote = RemoteChain(f"test_chains:{target}", args, stages, "test chain")
    return remote, stages, said


def _started(said, line="sleep ..."):
    deadline = time.monotonic() + 60
    while line not in said and time.monotonic() < deadline:
        time.sleep(0.05)
    assert line in said


def test_second_process_gives_the_same_bits_in_the_callers_precision():
    x = np.linspace(0, 5, 1001)
    for x64 in (True, False):
        with jax.enable_x64(x64):
            remote, stages, said = _remote("chain_ok", x)
            value, timings = remote.result()
            here = np.asarray(_work(jnp.asarray(x)))
        assert value["dtype"] == ("float64" if x64 else "float32")
        np.testing.assert_array_equal(value["y"], here)  # bitwise
        assert list(timings) == ["work"] and timings["work"] >= 0
        assert said[0] == "work ..." and said[1].startswith("work: done in ")
        assert not stages.failed.is_set()


def test_an_error_in_the_second_process_is_raised_here_and_stops_this_chain():
    remote, stages, said = _remote("chain_raises")
    with pytest.raises(ValueError, match="bad stage value 3") as info:
        remote.result()
    notes = "".join(getattr(info.value, "__notes__", []))
    assert "in the process running the test chain" in notes
    assert "chain_raises" in notes  # its traceback
    assert said[:3] == ["fine ...", said[1], "bad ..."]
    # This process's chain stops at its next stage.
    assert stages.failed.is_set()
    with pytest.raises(Cancelled):
        stages.run("next", lambda: 1)


def test_a_second_process_that_dies_is_a_clear_error():
    remote, stages, _ = _remote("chain_dies")
    with pytest.raises(RuntimeError, match="ended with exit code 7 before finishing"):
        remote.result()
    assert stages.failed.is_set()


def test_stop_kills_a_running_second_process():
    remote, _, said = _remote("chain_sleeps")
    _started(said)
    start = time.monotonic()
    remote.stop()
    assert time.monotonic() - start < 30
    assert remote._process.returncode != 0


def test_a_failing_stage_sets_the_flag_and_later_stages_do_not_start():
    stages = Stages(lambda text: None)
    with pytest.raises(ZeroDivisionError):
        stages.run("divide", lambda: 1 / 0)
    ran = []
    with pytest.raises(Cancelled):
        stages.run("after", ran.append, 1)
    assert ran == [] and "after" not in stages.timings


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return any(
                line.split()[1:2] == ["Z"] for line in f if line.startswith("State:")
            )
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc to watch a pid")
def test_the_second_process_stops_itself_when_its_caller_is_killed(tmp_path):
    import signal
    import subprocess
    import sys

    script = (
        "import sys, time\n"
        f"sys.path.insert(0, {os.path.dirname(__file__)!r})\n"
        "from test_chains import _remote\n"
        "remote, _, said = _remote('chain_sleeps')\n"
        "while 'sleep ...' not in said: time.sleep(0.05)\n"
        "print(remote._process.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    caller = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    try:
        child = int(caller.stdout.readline())
        assert not _gone(child)
        caller.send_signal(signal.SIGKILL)
        caller.wait()
        deadline = time.monotonic() + 20
        while not _gone(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _gone(child), "the second process outlived its killed caller"
    finally:
        caller.kill()


# --- CPU affinity (`CpuSplit`) ------------------------------------------------------

_SPLITS = CpuSplit.start() is not None
_needs_split = pytest.mark.skipif(
    not _SPLITS, reason="needs two CPUs and per-thread affinity (Linux /proc)"
)


def _thread_cpus(pid: int) -> list[frozenset]:
    out = []
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            out.append(frozenset(os.sched_getaffinity(int(t))))
        except ProcessLookupError:  # the thread ended meanwhile
            pass
    return out


@_needs_split
def test_the_processes_are_held_on_disjoint_halves_until_one_chain_ends():
    before = frozenset(os.sched_getaffinity(0))
    remote, _, said = _remote("chain_sleeps")
    try:
        # Held from its start: the threads it has started since (JAX's pools among
        # them, up by the time its stage runs) are held with it.
        _started(said)
        split = remote._cpus
        assert set(_thread_cpus(os.getpid())) == {split.mine}
        assert set(_thread_cpus(remote._process.pid)) == {split.other}
        assert split.mine and split.other and not split.mine & split.other
        assert split.mine | split.other == before
        remote._cpus.release_other()  # what `result()` does first
        assert set(_thread_cpus(remote._process.pid)) == {before}
    finally:
        remote.stop()
    assert set(_thread_cpus(os.getpid())) == {before}


@_needs_split
def test_this_process_gets_its_cpus_back_when_the_other_chain_is_done():
    before = frozenset(os.sched_getaffinity(0))
    remote, _, _ = _remote("chain_ok", np.linspace(0, 1, 11))
    assert frozenset(os.sched_getaffinity(0)) == remote._cpus.mine
    remote.result()
    assert set(_thread_cpus(os.getpid())) == {before}


@_needs_split
def test_a_callers_thread_keeps_its_own_affinity_and_a_dead_worker_releases_cpus():
    import threading

    before = frozenset(os.sched_getaffinity(0))
    own = frozenset({max(before)})
    ready, done, tid = threading.Event(), threading.Event(), []

    def pinned():
        tid.append(threading.get_native_id())
        os.sched_setaffinity(0, own)
        ready.set()
        done.wait(120)

    thread = threading.Thread(target=pinned)
    thread.start()
    try:
        ready.wait(60)
        remote, _, _ = _remote("chain_dies")
        with pytest.raises(RuntimeError, match="exit code 7"):
            remote.result()
        assert frozenset(os.sched_getaffinity(tid[0])) == own
        assert frozenset(os.sched_getaffinity(0)) == before
    finally:
        done.set()
        thread.join()


def test_no_split_when_turned_off(monkeypatch):
    monkeypatch.setenv("JAXCMSD_SPLIT_CPUS", "off")
    assert CpuSplit.start() is None
    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    remote, _, _ = _remote("chain_ok", np.zeros(3))
    assert remote._cpus is None
    if before is not None:
        assert os.sched_getaffinity(0) == before
    remote.result()


@_needs_split
def test_a_failure_while_starting_leaves_no_process_and_no_cpu_held(monkeypatch):
    import threading

    before = frozenset(os.sched_getaffinity(0))
    started = []
    real_spawn = CpuSplit.spawn

    def spawn(self, start):
        process = real_spawn(self, start)
        started.append(process)
        return process

    def refuse(self):
        raise KeyboardInterrupt  # e.g. Ctrl-C just as the listener starts

    monkeypatch.setattr(CpuSplit, "spawn", spawn)
    monkeypatch.setattr(threading.Thread, "start", refuse)
    with pytest.raises(KeyboardInterrupt):
        _remote("chain_sleeps")
    monkeypatch.undo()
    (process,) = started
    assert process.poll() is not None  # killed and reaped
    assert set(_thread_cpus(os.getpid())) == {before}


@_needs_split
def test_the_second_process_is_held_from_its_start():
    split = CpuSplit.start()
    import subprocess
    import sys

    process = split.spawn(
        lambda: subprocess.Popen(
            [sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
            stdout=subprocess.PIPE,
            text=True,
        )
    )
    try:
        # Its first instruction already ran on the second half.
        assert process.communicate(timeout=60)[0].strip() == str(sorted(split.other))
    finally:
        split.restore()
    assert set(_thread_cpus(os.getpid())) == {split.cpus}
