"""JAX's persistent compilation cache for jaxcmsd's applications.

Tracing and compiling are a large part of a short jaxcmsd run (about half of
``jaxcmsd reproduce``'s time on a 2-core machine): the same programs are compiled
again in every new process. JAX can keep compiled programs on disk and reuse them
across processes; `enable_compilation_cache` switches that on for the command line
(the `jaxcmsd` console script calls it) or for a user's own script. The library
itself never changes JAX's configuration: importing jaxcmsd enables nothing.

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
"""

import os
import warnings
from pathlib import Path

import jax

ENV = "JAXCMSD_CACHE_DIR"
_OFF = {"off", "0", "none", "false", "no", ""}
_DEFAULT_MAX_BYTES = 2 * 1024**3


def compilation_cache_dir() -> Path | None:
    """The directory `enable_compilation_cache` would use (from the environment), or
    `None` when ``JAXCMSD_CACHE_DIR`` disables the cache."""
    value = os.environ.get(ENV)
    if value is not None:
        if value.strip().lower() in _OFF:
            return None
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxcmsd" / "jax"


def enable_compilation_cache(
    path=None, *, max_bytes: int = _DEFAULT_MAX_BYTES, min_compile_seconds=0.1
) -> Path | None:
    """Switch on JAX's persistent compilation cache (see the module docstring).

    **Arguments:**

    - `path`: the cache directory; default `compilation_cache_dir()` (the
      environment's choice, which may be "off").
    - `max_bytes`: the cache's size limit (least recently used entries are evicted;
      the limit also turns on the file lock that makes sharing safe).
    - `min_compile_seconds`: programs that compile faster than this are not stored
      (JAX's default is 1 s; most of jaxcmsd's programs take 0.1-1 s).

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
    already = jax.config.jax_compilation_cache_dir
    if already:
        return Path(already)
    directory = compilation_cache_dir() if path is None else Path(path).expanduser()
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
    return directory
