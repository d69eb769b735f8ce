"""Stages of the reproduction, and a chain of them run in a second Python process.

`jaxcmsd reproduce` is two independent chains of stages: the identification and control
studies, and the gray-box and adaptive studies (neither uses the other's results). On a
machine with few cores most of a stage's time is one core's work: tracing (Python, under
the interpreter's lock), XLA's compile, and scans whose steps are too small to split
over threads. So the second chain runs in a second process (`RemoteChain`), at the same
time as the first: a thread in the same process would not do, tracing holds the lock (a
two-thread variant saved less time than a second process does, and was not kept).

The second process runs exactly the computation the first would (the same
programs, arguments and keys; XLA on CPU is deterministic), so ``report.json`` is
the same run to run, bit for bit, and the same as with one process apart from the
timings and the last bits of a few gray-box standard errors (see "CPUs" below;
`tests/test_chains.py` checks a second process's results bitwise). It is a
fresh interpreter (``python -m jaxcmsd.paper._worker``), not a fork of this one
and not a ``multiprocessing`` spawn: nothing of the caller's script is imported or
run again in it. It gets the caller's 64-bit mode and compilation-cache settings, and
its stage messages are printed by this process as they come. Its results come back
pickled through a pipe. If it fails, the error is raised here with its traceback
attached; if it dies (killed, out of memory), a `RuntimeError` says so with its exit
code; if this process's chain fails or is interrupted, it is stopped; if this
process is killed, it stops itself within a second. Pickle is used only on that
private pipe between the two processes of one run, never for a file: saved results
stay pickle-free (`jaxcmsd.io`).

**CPUs.** While both chains run, each process is held on its own half of this process's
CPUs (Linux: every thread's affinity; `CpuSplit`). Unheld, each process had thread pools
for every core (XLA's, OpenBLAS's), the two took turns on the cores and spent the
difference waiting and spinning (benchmarks/README.md has the timings). This process
gets the lower half of its CPUs (``floor(n / 2)``), the second process the rest; the
split was measured on two CPUs only. The second process is started from a thread held on
its half, so it is held from its first instruction and its pools are made for its half
(one thread here). A product split over one thread rounds differently from one split
over two, so the gray-box coverage's standard errors (the noisy fit's and the spread
over them) differ from a one-process run's in their last bits (2e-15 relative,
measured); every other value is the same, and a default run gives the same bits each
time. When one chain ends, the other gets all the CPUs back (the second process from
this one, which changes its threads' affinities, when this chain is done; this one when
the second's outcome arrives, with the caller's threads given their own affinities back,
and again when `result()` or `stop()` returns, failed or not).
``JAXCMSD_SPLIT_CPUS=off`` leaves affinities alone (the report is then a one-process
run's, bit for bit); so does a process with one CPU or a system without per-thread
affinity.
"""

import contextlib
import dataclasses
import importlib
import os
import pickle
import struct
import subprocess
import sys
import threading
import time
import traceback

import equinox as eqx
import jax

import jaxcmsd as jc

__all__ = ["Cancelled", "CpuSplit", "RemoteChain", "Stages"]

#: JAX settings a second process must share with this one (besides the
#: environment, which it inherits): the persistent compilation cache's.
_SHARED_SETTINGS = (
    "jax_compilation_cache_dir",
    "jax_compilation_cache_max_size",
    "jax_persistent_cache_min_compile_time_secs",
)
_HEADER = struct.Struct("<Q")


def _is_result(x) -> bool:
    """A study's result: a plain dataclass instance (not a pytree like eqx.Module)."""
    return dataclasses.is_dataclass(x) and not isinstance(x, (type, eqx.Module))


def _block_until_ready(out):
    """Wait for every array in `out`, also inside the studies' dataclasses (which
    `jax.block_until_ready` sees as leaves), so that a stage's time is its own."""

    def arrays(x):
        if not _is_result(x):
            return x
        return [
            jax.tree.map(arrays, getattr(x, f.name), is_leaf=_is_result)
            for f in dataclasses.fields(x)
        ]

    jax.block_until_ready(jax.tree.map(arrays, out, is_leaf=_is_result))


class Cancelled(Exception):
    """A stage not started because the other chain failed."""


class Stages:
    """Runs a chain's stages: prints each as it starts and ends, with its time
    (each message one whole line, through `say`), and keeps the timings. Once
    `failed` is set (by this chain or by the other) no further stage starts: `run`
    raises `Cancelled`."""

    def __init__(self, say):
        self.timings = {}
        self.failed = threading.Event()
        self._say = say

    def run(self, name, fn, *args, **kwargs):
        if self.failed.is_set():
            raise Cancelled(name)
        self._say(f"{name} ...")
        start = time.perf_counter()
        try:
            out = fn(*args, **kwargs)
            _block_until_ready(out)
        except BaseException:
            self.failed.set()
            raise
        elapsed = time.perf_counter() - start
        self.timings[name] = round(elapsed, 3)
        self._say(f"{name}: done in {elapsed:.2f} s")
        return out


def _threads(pid: int) -> list[int]:
    """The thread ids of process `pid` (empty where /proc does not list them)."""
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def _set_affinity(pid: int, cpus) -> None:
    """Every thread of process `pid` onto `cpus`; threads created later inherit
    their creator's. Best effort: a thread that ended meanwhile is skipped."""
    for tid in _threads(pid):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(tid, cpus)


class CpuSplit:
    """This process and a second one, each held on half of this process's CPUs
    while both work (see the module docstring, "CPUs").

    `CpuSplit.start()` returns one, or `None` where nothing is split
    (``JAXCMSD_SPLIT_CPUS=off``, fewer than two CPUs, no per-thread affinity).
    `cpus` are the CPUs this process's calling thread had then; this process gets
    the lower half (``floor(n / 2)`` of them), the second process the rest.
    `spawn(start)` starts the second process on its half and holds this process
    on its own; `release_other()` gives the second process all of `cpus` (this
    process has finished its chain); `restore()` gives this process's threads
    their own affinities back (threads started since: `cpus`). Each changes the
    threads that exist when it runs, may be called more than once, and from any
    thread.
    """

    def __init__(self, cpus: frozenset):
        self.cpus = cpus
        ordered = sorted(cpus)
        half = len(ordered) // 2
        self.mine, self.other = frozenset(ordered[:half]), frozenset(ordered[half:])
        self._saved = {}
        self._held = None
        self._lock = threading.Lock()

    @classmethod
    def start(cls) -> "CpuSplit | None":
        setting = os.environ.get("JAXCMSD_SPLIT_CPUS", "").strip().lower()
        if setting in ("0", "off", "false", "no"):
            return None
        if not (hasattr(os, "sched_getaffinity") and hasattr(os, "sched_setaffinity")):
            return None
        if not _threads(os.getpid()):
            return None
        cpus = frozenset(os.sched_getaffinity(0))
        return cls(cpus) if len(cpus) >= 2 else None

    def _save(self) -> None:
        for tid in _threads(os.getpid()):
            with contextlib.suppress(OSError):
                self._saved.setdefault(tid, os.sched_getaffinity(tid))

    def spawn(self, start):
        """`start()`, which starts the second process, run with this thread on the
        second half: a process starts on its starter's CPUs, so it is held from its
        first instruction (its thread pools, OpenBLAS's at NumPy's import among
        them, are made for its half). Then this process is held on the first half.
        Returns what `start()` returns (a `subprocess.Popen`)."""
        with self._lock:
            self._save()
            mine = self._saved.get(threading.get_native_id(), self.cpus)
            os.sched_setaffinity(0, self.other)
            try:
                process = start()
            finally:
                os.sched_setaffinity(0, mine)
            self._held = process.pid
            _set_affinity(os.getpid(), self.mine)
        return process

    def release_other(self) -> None:
        with self._lock:
            if self._held is not None:
                _set_affinity(self._held, self.cpus)
                self._held = None

    def restore(self) -> None:
        with self._lock:
            self._held = None
            for tid in _threads(os.getpid()):
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(tid, self._saved.get(tid, self.cpus))


def _target(path: str):
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


class RemoteChain:
    """`target(stages, *args)` (a ``"module:function"`` path) run in a second
    Python process; `result()` waits for it and returns ``(value, timings)``.

    `stages` is this process's: the other process's stage messages are said
    through it, and its `failed` flag is set when the other process fails, so that
    this process's chain stops at its next stage.
    """

    def __init__(self, target: str, args: tuple, stages: Stages, label: str):
        self.label = label
        self._stages = stages
        self._outcome = None
        read, write = os.pipe()
        settings = {name: getattr(jax.config, name) for name in _SHARED_SETTINGS}
        settings["callbacks"] = jc.compilation_cache_callbacks()
        job = pickle.dumps((target, args, bool(jax.config.x64_enabled), settings))
        env = dict(os.environ)
        # The same modules as here: the caller's import path, not a fresh one's.
        env["PYTHONPATH"] = os.pathsep.join(
            os.path.abspath(p) if p else os.getcwd() for p in sys.path
        )
        self._cpus = None

        def start():
            return subprocess.Popen(
                [sys.executable, "-m", "jaxcmsd.paper._worker", str(write)],
                stdin=subprocess.PIPE,
                stdout=sys.__stderr__.fileno() if sys.__stderr__ else None,
                pass_fds=(write,),
                env=env,
            )

        try:
            self._cpus = CpuSplit.start()
            if self._cpus is None:
                self._process = start()
            else:  # the second process held from its start (see the docstring)
                self._process = self._cpus.spawn(start)
        except BaseException:
            os.close(read)
            self._restore_cpus()
            raise
        finally:
            os.close(write)
        self._pipe = os.fdopen(read, "rb")
        try:
            # A process that died at once is reported by `result()`, with its exit
            # code.
            with contextlib.suppress(BrokenPipeError):
                self._process.stdin.write(job)
                self._process.stdin.close()
            self._listener = threading.Thread(target=self._listen, daemon=True)
            self._listener.start()
        except BaseException:  # no second process left running, no CPU left held
            self._process.kill()
            self._process.wait()
            with contextlib.suppress(OSError):
                self._process.stdin.close()
            self._pipe.close()
            self._restore_cpus()
            raise

    def _restore_cpus(self):
        if self._cpus is not None:
            self._cpus.restore()

    def _listen(self):
        try:
            while True:
                header = self._pipe.read(_HEADER.size)
                if len(header) < _HEADER.size:
                    break
                (size,) = _HEADER.unpack(header)
                message = pickle.loads(self._pipe.read(size))
                if message[0] == "say":
                    self._stages._say(message[1])
                else:
                    self._outcome = message
                    break
        except Exception as e:  # an unreadable message is a failure, not a hang
            self._outcome = ("failed", e, traceback.format_exc())
        finally:
            self._pipe.close()
            self._restore_cpus()  # the other chain has ended: all CPUs again
            if self._outcome is None or self._outcome[0] != "done":
                self._stages.failed.set()

    def result(self):
        """Wait for the other process; return ``(value, timings)`` or raise its
        error (with its traceback as a note). This process's chain is done, so
        the other gets every CPU meanwhile."""
        if self._cpus is not None:
            self._cpus.release_other()
        self._listener.join()
        code = self._process.wait()
        self._restore_cpus()  # again: a thread started while the listener restored
        if self._outcome is None:
            raise RuntimeError(
                f"the process running the {self.label} ended with exit code {code} "
                "before finishing (killed, or out of memory?)"
            )
        if self._outcome[0] == "failed":
            _, error, trace = self._outcome
            error.add_note(f"(in the process running the {self.label})\n{trace}")
            raise error
        _, value, timings = self._outcome
        return value, timings

    def stop(self):
        """Stop the other process (this process's chain failed or was
        interrupted) and wait for it."""
        try:
            if self._process.poll() is None:
                self._process.kill()
            self._process.wait()
            self._listener.join()
        finally:
            self._restore_cpus()


def worker_main(fd: int) -> None:
    """The second process: read the job from stdin, run it, send its messages and
    its outcome through the pipe `fd` (length-prefixed pickles)."""
    pipe = os.fdopen(fd, "wb")
    lock = threading.Lock()

    def send(message):
        data = pickle.dumps(message)
        with lock:
            pipe.write(_HEADER.pack(len(data)) + data)
            pipe.flush()

    parent = os.getppid()

    def orphaned():  # the caller was killed (SIGKILL: no chance to stop us): stop
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=orphaned, daemon=True).start()
    target, args, x64, settings = pickle.load(sys.stdin.buffer)
    callbacks = settings.pop("callbacks")
    for name, value in settings.items():
        jax.config.update(name, value)
    if callbacks and settings["jax_compilation_cache_dir"]:
        jc.cache_programs_with_callbacks()
    stages = Stages(lambda text: send(("say", text)))
    try:
        with jax.enable_x64(x64):
            value = _target(target)(stages, *args)
        send(("done", value, stages.timings))
    except BaseException as e:
        trace = traceback.format_exc()
        try:
            send(("failed", e, trace))
        except Exception:  # an error that does not pickle: its text does
            send(("failed", RuntimeError(f"{type(e).__name__}: {e}"), trace))
    finally:
        pipe.close()
