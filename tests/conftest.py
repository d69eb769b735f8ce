import gc
import os

import jax
import pytest
from hypothesis import HealthCheck, settings

import jaxcmsd

# XLA's classic CPU fusion emitters, as the `jaxcmsd` console script uses them: the
# suite is mostly compiling, and they compile about 40 % faster (the results agree
# to rounding; see `jaxcmsd.faster_cpu_compiles`). Before any computation; the
# suite's subprocesses inherit it. `JAXCMSD_FAST_COMPILE=off` runs the suite with
# XLA's default emitters.
jaxcmsd.faster_cpu_compiles()

# The library never touches precision; the tests choose float64 and pass float32
# arrays explicitly where float32 behaviour is under test.
jax.config.update("jax_enable_x64", True)

# The console script turns JAX's persistent compilation cache on (a per-user
# directory); the suite's subprocesses stay hermetic: no cache unless a test asks.
os.environ.setdefault("JAXCMSD_CACHE_DIR", "off")

# The fuzzing harness (tests/test_fuzz.py). The default profile is small and
# derandomized, so every CI run tries the same examples (no example database, no
# deadline: a JAX compile is slow and variable); `HYPOTHESIS_PROFILE=nightly`
# tries many more, from a fresh random seed each night. Each property sets its own
# default budget; test_fuzz.py scales it by the profile's `max_examples`.
_SUPPRESSED = [HealthCheck.too_slow, HealthCheck.data_too_large]
settings.register_profile(
    "default",
    max_examples=10,
    deadline=None,
    derandomize=True,
    database=None,
    print_blob=True,
    suppress_health_check=_SUPPRESSED,
)
settings.register_profile(
    "nightly",
    max_examples=200,
    deadline=None,
    derandomize=False,
    database=None,
    print_blob=True,
    suppress_health_check=_SUPPRESSED,
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture
def key():
    return jax.random.key(1234)


# --- compiled programs ----------------------------------------------------------------
# Every compiled XLA CPU program keeps three memory mappings of its machine code
# while JAX's caches hold it, and Linux allows a process 65,530 (vm.max_map_count).
# A worker of the whole suite compiles more programs than that allows: past the
# limit XLA's next compile crashes the worker (a segmentation fault or an abort in
# `backend_compile_and_load`). After a test module, once the worker holds more than
# `_MAX_MAPS` mappings, JAX's caches are cleared (programs shared between modules
# are then compiled again; below the line nothing changes).
_MAX_MAPS = 30_000


def _memory_maps() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: no such limit to watch
        return 0


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    if _memory_maps() > _MAX_MAPS:
        jax.clear_caches()
        gc.collect()


# --- slow tests --------------------------------------------------------------------
# `pytest` here runs the default suite: the tests marked `slow` (end-to-end runs of
# the command line, the notebooks, multi-process and multi-device runs, long
# Monte-Carlo checks; ``pytest -m slow --collect-only -q`` lists them) are
# deselected, so that it stays well under 15 minutes on a 2-core machine. They run
# under CI (``CI=true``, as the project's CI sets it and as tests/helpers.py reads
# it: CI runs the whole suite), with ``JAXCMSD_SLOW_TESTS=1``, when a marker
# expression (``-m slow`` runs only them) or a keyword (``-k``) is given, or when a
# test is named by its node id (``tests/test_x.py::test_y``).
_TRUE = {"1", "true", "yes", "on"}


def _run_slow(config) -> bool:
    if config.option.markexpr or config.option.keyword:
        return True  # the caller's -m or -k decides
    if any("::" in str(arg) for arg in config.args):
        return True  # a test asked for by name runs
    return (
        os.environ.get("CI") == "true"
        or os.environ.get("JAXCMSD_SLOW_TESTS", "").strip().lower() in _TRUE
    )


def pytest_collection_modifyitems(config, items):
    if _run_slow(config):
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]


def pytest_report_header(config):
    if _run_slow(config):
        return "jaxcmsd: slow tests included"
    return (
        "jaxcmsd: slow tests deselected (the default suite); CI=true, "
        "JAXCMSD_SLOW_TESTS=1, -k or a node id runs them too, -m slow only them"
    )
