"""JAX's persistent compilation cache for jaxcmsd's applications.

Tracing and compiling are a large part of a short jaxcmsd run: the same programs
are compiled again in every new process. JAX can keep compiled programs on disk and
reuse them across processes; `enable_compilation_cache` switches that on for the
command line (the `jaxcmsd` console script calls it) or for a user's own script.
The library itself never changes JAX's configuration: importing jaxcmsd enables
nothing.

**Where.** ``$JAXCMSD_CACHE_DIR`` if set; else ``$XDG_CACHE_HOME/jaxcmsd/jax`` (by
default ``~/.cache/jaxcmsd/jax``). ``JAXCMSD_CACHE_DIR=off`` (or ``0``, ``none``,
``false``, empty) disables it. A cache directory the caller has already given JAX
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is left as it is.

**Safe to share.** Two processes may use one directory at once: the cache is given a
size limit (`max_bytes`, default 2 GiB), which makes JAX guard every read and write
with a file lock (the `filelock` package) and evict the least recently used entries
past the limit. Without the lock JAX writes an entry in place, and a second process
could read it half written. A cache entry is keyed by the program, the JAX and
jaxlib versions, the backend and the compile options, so a stale entry is never
reused; a cache JAX cannot read is a warning and a recompile, never a wrong result.

**Programs with host callbacks are cached too.** Every `eqx.error_if` (jaxcmsd's
run-time checks, and diffrax's and optimistix's) is a host callback, and JAX itself
never stores a program that has one: the callbacks are Python functions, which it cannot
serialise (``jax/_src/compiler.py::_cache_write``). Left at that, none of jaxcmsd's
large programs was ever cached. A compiled program refers to its callbacks only by their
index in the list that the lowering makes, and jaxlib's ``deserialize_executable`` takes
that list (``host_callbacks=``), so `enable_compilation_cache` also stores such programs
and, on a hit, loads them with the callbacks of this run's own lowering of the same
program: the same functions, in the same order, with this run's error messages. These
entries are stored under their JAX key with a suffix (``-jaxcmsd-callbacks``), so that a
process using JAX's cache directly on the same directory never finds them (it could not
supply the callbacks). This relies on three private JAX functions;
`enable_compilation_cache` checks their signatures and, if JAX has changed them, leaves
JAX's own behaviour (callbacks uncached) in place with a warning.
``JAXCMSD_CACHE_CALLBACKS=off`` turns just this part off.

**Compiling faster on a CPU** (`faster_cpu_compiles`). Most of what is left of a
cold run's compile time is XLA's CPU code generation. Its newer fusion emitters
(jaxlib 0.10's default) take longer to compile jaxcmsd's programs than the classic
ones, which run them no slower; ``--xla_cpu_use_fusion_emitters=false`` selects the
classic ones (benchmarks/README.md has the timings; the reports agree to rounding).
The flag is CPU-only (GPU code generation is untouched) and must be in
``XLA_FLAGS`` before JAX starts its backends, so `faster_cpu_compiles` is an
explicit call for the start of a program, as the `jaxcmsd` console script and the
test suite make it; the library never makes it on import.
"""

import functools
import inspect
import os
import threading
import warnings
from pathlib import Path

import jax
import jaxlib

ENV = "JAXCMSD_CACHE_DIR"
CALLBACKS_ENV = "JAXCMSD_CACHE_CALLBACKS"
#: The suffix of the cache keys of programs stored with host callbacks.
CALLBACK_KEY_SUFFIX = "-jaxcmsd-callbacks"
_OFF = {"off", "0", "none", "false", "no", ""}
_DEFAULT_MAX_BYTES = 2 * 1024**3
FAST_COMPILE_ENV = "JAXCMSD_FAST_COMPILE"
#: The XLA flags `faster_cpu_compiles` adds (CPU code generation only).
FAST_CPU_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
# The jaxlib releases ("major.minor") whose XLA was checked to know these flags: XLA
# aborts the whole process on a flag it does not know, so on any other release
# `faster_cpu_compiles` adds nothing.
_FAST_COMPILE_JAXLIB = {"0.10"}


def faster_cpu_compiles() -> tuple[str, ...]:
    """Make XLA's CPU compiler faster for the rest of this process, by adding
    `FAST_CPU_COMPILE_FLAGS` to ``XLA_FLAGS``: XLA's classic CPU code generation,
    which compiles jaxcmsd's programs in less time than the newer fusion emitters
    (jaxlib 0.10's default) and runs them no slower (why, and when to use it:
    [precision, compilation and speed](../guides/precision-and-speed.md)). Call it
    at the start of a program, before JAX computes anything; `jax_enable_x64` and
    every other setting are left alone. Child processes inherit the flags through
    the environment.

    **Returns:** the flags added: none when ``JAXCMSD_FAST_COMPILE`` is off, when
    ``XLA_FLAGS`` already sets them (the caller's choice wins), on a jaxlib release
    they were not checked on, or when JAX's backends have already started (too late
    for XLA to read them; a warning says so).
    """
    if os.environ.get(FAST_COMPILE_ENV, "on").strip().lower() in _OFF:
        return ()
    if ".".join(jaxlib.__version__.split(".")[:2]) not in _FAST_COMPILE_JAXLIB:
        return ()
    current = os.environ.get("XLA_FLAGS", "")
    named = {flag.split("=", 1)[0] for flag in current.split()}
    added = tuple(f for f in FAST_CPU_COMPILE_FLAGS if f.split("=", 1)[0] not in named)
    if not added:
        return ()
    from jax._src import xla_bridge  # private: asked once, and guarded below

    started = getattr(xla_bridge, "backends_are_initialized", None)
    if started is None or started():
        warnings.warn(
            "faster_cpu_compiles: JAX's backends have already started (or this JAX "
            "cannot say), so XLA would not read new flags; call it before the "
            "first computation",
            stacklevel=2,
        )
        return ()
    os.environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return added


def _expanded(path, what: str) -> Path:
    """`path` with a leading ``~`` or ``~user`` expanded; `ValueError` naming `what`
    if it cannot be (no such user, no home directory)."""
    try:
        return Path(path).expanduser()
    except RuntimeError:  # pathlib: "Could not determine home directory."
        user = Path(path).parts[0]
        raise ValueError(
            f"{what}={str(path)!r}: cannot expand {user!r} (no such user, or no home "
            "directory)"
        ) from None


def _default_cache_dir() -> tuple[Path, Path, str]:
    """The default cache directory, the existing folder it must lie under and what
    that folder is: the home directory (``~/.cache/jaxcmsd/jax``), or the parent of
    an absolute ``XDG_CACHE_HOME`` (a relative one is ignored, as the XDG
    specification says)."""
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):
        base = Path(xdg)
        return base / "jaxcmsd" / "jax", base.parent, "XDG_CACHE_HOME's folder"
    env = os.environ.get("HOME")
    if env is not None and not os.path.isabs(env):
        # Python would take "" for "/" and "x" for a folder under the current one.
        raise ValueError(f"HOME={env!r} is not an absolute path")
    home = _expanded("~", "HOME")
    return home / ".cache" / "jaxcmsd" / "jax", home, "the home directory"


def compilation_cache_dir() -> Path | None:
    """The directory `enable_compilation_cache` would use (from the environment), or
    `None` when ``JAXCMSD_CACHE_DIR`` disables the cache.

    **Returns:** a `Path`: ``$JAXCMSD_CACHE_DIR`` (with ``~`` expanded) if set,
    else ``$XDG_CACHE_HOME/jaxcmsd/jax`` for an absolute ``XDG_CACHE_HOME``, else
    ``~/.cache/jaxcmsd/jax``; or `None` for ``JAXCMSD_CACHE_DIR=off`` (or ``0``,
    ``none``, ``false``, ``no``, empty). It only reads the environment: the
    directory is neither created nor checked, and a cache directory already given
    to JAX (which `enable_compilation_cache` would keep) is not consulted.

    **Raises:** `ValueError` when the environment names a directory that cannot be
    spelled out (``JAXCMSD_CACHE_DIR=~nouser/x``, no home directory, or a ``HOME``
    that is not an absolute path)."""
    value = os.environ.get(ENV)
    if value is not None:
        if value.strip().lower() in _OFF:
            return None
        return _expanded(value, ENV)
    return _default_cache_dir()[0]


def enable_compilation_cache(
    path: str | os.PathLike[str] | None = None,
    *,
    max_bytes: int = _DEFAULT_MAX_BYTES,
    min_compile_seconds: float = 0.1,
    callbacks: bool | None = None,
) -> Path | None:
    """Switch on JAX's persistent compilation cache, so that a new process reuses the
    programs an earlier one compiled: in ``$JAXCMSD_CACHE_DIR`` (``off`` disables
    it), else ``$XDG_CACHE_HOME/jaxcmsd/jax`` (by default ``~/.cache/jaxcmsd/jax``).
    Safe to share between processes (a size limit and a file lock), and it also
    stores programs with host callbacks (`eqx.error_if`), which JAX alone never
    caches. The details: [precision, compilation and
    speed](../guides/precision-and-speed.md).

    The library never calls it on import; the `jaxcmsd` command does.

    ```python
    import jaxcmsd as jc

    jc.enable_compilation_cache()  # at the start of a script, before compiling
    ```

    **Arguments:**

    - `path`: the cache directory; default `compilation_cache_dir()` (the
      environment's choice, which may be "off").
    - `max_bytes`: the cache's size limit (least recently used entries are evicted;
      the limit also turns on the file lock that makes sharing safe).
    - `min_compile_seconds`: programs that compile faster than this are not stored
      (JAX's default is 1 s, which would leave out most of jaxcmsd's programs).
    - `callbacks`: also cache programs with host callbacks (`eqx.error_if`'s; see
      `cache_programs_with_callbacks`); default on, unless
      ``JAXCMSD_CACHE_CALLBACKS`` is off.

    **Returns:** the directory in use, or `None` if the cache is off: disabled by
    the environment, or its directory cannot be created or written (then a warning
    says why and everything runs as without a cache).

    **Raises:** `ValueError` for a `max_bytes` that is not a positive int, or a
    negative `min_compile_seconds`.
    """
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 1:
        raise ValueError(f"max_bytes must be a positive int, got {max_bytes!r}")
    if not min_compile_seconds >= 0:
        raise ValueError(
            f"min_compile_seconds must be >= 0, got {min_compile_seconds!r}"
        )
    if callbacks is None:
        callbacks = os.environ.get(CALLBACKS_ENV, "on").strip().lower() not in _OFF
    already = jax.config.jax_compilation_cache_dir
    if already:
        if callbacks:
            cache_programs_with_callbacks()
        return Path(already)
    try:
        if path is not None:
            directory = _expanded(path, "path")
        elif os.environ.get(ENV) is not None:
            directory = compilation_cache_dir()  # (None: "off")
        else:
            # The default is made under the home directory (or XDG_CACHE_HOME's
            # folder) only where that exists: a HOME pointing nowhere is not created.
            directory, anchor, what = _default_cache_dir()
            if not anchor.is_dir():
                raise ValueError(f"{what} {anchor} does not exist")
    except ValueError as e:
        warnings.warn(
            f"jaxcmsd: no compilation cache directory: {e}; running without a cache "
            f"(set {ENV} to a folder, or {ENV}=off)",
            stacklevel=2,
        )
        return None
    if directory is None:
        return None
    try:
        import filelock  # noqa: F401  (JAX needs it for the size limit's lock)
    except ImportError:  # pragma: no cover - a dependency of jaxcmsd
        warnings.warn(
            "jaxcmsd: the compilation cache needs the filelock package to be safe "
            "between processes; running without a cache",
            stacklevel=2,
        )
        return None
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".jaxcmsd-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        warnings.warn(
            f"jaxcmsd: compilation cache directory {directory} is not writable "
            f"({e.strerror or e}); running without a cache (set {ENV} to move it, "
            f"or {ENV}=off)",
            stacklevel=2,
        )
        return None
    try:  # JAX decides once, at the first compile, whether to use the cache
        from jax._src import compilation_cache as _jax_cache

        decided = bool(getattr(_jax_cache, "_cache_checked", False))
    except ImportError:  # pragma: no cover - JAX's internals moved
        decided = False
    if decided:
        warnings.warn(
            "jaxcmsd: enable_compilation_cache() was called after JAX compiled "
            "something in this process; JAX only picks the cache up at its first "
            "compile, so call it first (the jaxcmsd command does)",
            stacklevel=2,
        )
    jax.config.update("jax_compilation_cache_max_size", int(max_bytes))
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds)
    )
    jax.config.update("jax_compilation_cache_dir", str(directory))
    if callbacks:
        cache_programs_with_callbacks()
    return directory


# The host callbacks of the program being compiled in this thread (set around JAX's
# `compile_or_get_cached`, read by the cache lookup below it).
_compiling = threading.local()


def _parameters(fn) -> list[str]:
    try:
        return list(inspect.signature(fn).parameters)
    except (TypeError, ValueError):  # pragma: no cover - not introspectable
        return []


def _as_written_for(compiler, cc) -> bool:
    """Whether JAX's private functions that `cache_programs_with_callbacks` wraps
    are there with the signatures it was written for (jax 0.10)."""
    if compiler is None:
        return False
    get = _parameters(getattr(cc, "get_executable_and_time", None))
    cogc = _parameters(getattr(compiler, "compile_or_get_cached", None))
    write = _parameters(getattr(compiler, "_cache_write", None))
    return (
        "host_callbacks" in cogc
        and write[:1] == ["cache_key"] and write[-1:] == ["host_callbacks"]
        and get == ["cache_key", "compile_options", "backend", "executable_devices"]
        and all(hasattr(cc, f) for f in
                ("_get_cache", "decompress_executable", "extract_executable_and_time"))
    )  # fmt: skip


def compilation_cache_callbacks() -> bool:
    """Whether this process's persistent cache stores programs with host callbacks
    (`enable_compilation_cache` has turned that on).

    **Returns:** `True` once [`jaxcmsd.cache_programs_with_callbacks`][] has taken
    effect in this process (`enable_compilation_cache` calls it when it switches
    the cache on or finds it on, unless ``JAXCMSD_CACHE_CALLBACKS`` is off or
    `callbacks=False`), else `False`: never turned on, or this JAX is not the one
    it was written for. It says nothing of
    whether a cache directory is in use (`jax.config.jax_compilation_cache_dir`
    says that). Never raises.
    """
    try:
        from jax._src import compiler
    except ImportError:  # pragma: no cover - JAX's internals moved
        return False
    return bool(getattr(compiler, "_jaxcmsd_callbacks", False))


def cache_programs_with_callbacks() -> bool:
    """Let JAX's persistent cache store and load programs with host callbacks (every
    `eqx.error_if` is one). JAX itself never stores such a program, since it cannot
    serialise the Python callbacks; this stores them under a key of their own
    (suffix ``-jaxcmsd-callbacks``) and, on a hit, loads them with the callbacks of
    this run's own lowering of the same program. It relies on private JAX functions,
    whose signatures it checks first. Idempotent; `enable_compilation_cache` calls
    it.

    **Returns:** whether it is in effect: `False`, with a warning, if JAX's private
    functions it wraps are missing or have other signatures than the ones it was
    written for (then JAX behaves as it always does: such programs are compiled
    in every process, never stored).
    """
    try:
        from jax._src import compilation_cache as cc, compiler
    except ImportError:  # pragma: no cover - JAX's internals moved
        cc = compiler = None
    if compilation_cache_callbacks():
        return True
    if not _as_written_for(compiler, cc):
        warnings.warn(
            f"jaxcmsd: this JAX ({jax.__version__}) is not the one the cache's "
            "support for host callbacks was written for; programs with run-time "
            "checks are not cached (set JAXCMSD_CACHE_CALLBACKS=off to silence this)",
            stacklevel=3,
        )
        return False
    compile_or_get_cached = compiler.compile_or_get_cached
    position = _parameters(compile_or_get_cached).index("host_callbacks")
    cache_write = compiler._cache_write
    read = cc.get_executable_and_time

    @functools.wraps(compile_or_get_cached)
    def compile_or_get_cached_(*args, **kwargs):
        given = args[position] if len(args) > position else ()
        found = kwargs.get("host_callbacks", given)
        previous = getattr(_compiling, "callbacks", ())
        _compiling.callbacks = tuple(found or ())
        try:
            return compile_or_get_cached(*args, **kwargs)
        finally:
            _compiling.callbacks = previous

    write_signature = inspect.signature(cache_write)

    @functools.wraps(cache_write)
    def cache_write_(*args, **kwargs):
        bound = write_signature.bind(*args, **kwargs)
        if bound.arguments["host_callbacks"]:
            bound.arguments["cache_key"] += CALLBACK_KEY_SUFFIX
            bound.arguments["host_callbacks"] = ()
        return cache_write(*bound.args, **bound.kwargs)

    @functools.wraps(read)
    def read_(cache_key, compile_options, backend, executable_devices):
        callbacks = getattr(_compiling, "callbacks", ())
        if not callbacks:
            return read(cache_key, compile_options, backend, executable_devices)
        cache = cc._get_cache(backend)
        if cache is None:
            return None, None
        blob = cache.get(cache_key + CALLBACK_KEY_SUFFIX)
        if blob is None:
            return None, None
        serialized, compile_time = cc.extract_executable_and_time(
            cc.decompress_executable(blob)
        )
        executable = backend.deserialize_executable(
            serialized, executable_devices, compile_options,
            host_callbacks=list(callbacks),
        )  # fmt: skip
        return executable, compile_time

    compiler.compile_or_get_cached = compile_or_get_cached_
    compiler._cache_write = cache_write_
    cc.get_executable_and_time = read_
    compiler._jaxcmsd_callbacks = True
    return True
