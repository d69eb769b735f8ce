"""Atomic writes: the writing half of `jaxcmsd.io` (which re-exports every public name
here, and whose docstring says what every write guarantees): a file written under a
temporary name and moved into place (`atomic_write`), several files all or none
(`write_together`), one run's set of files into a folder (`staged_folder`), and the
clean-up of temporary files at SIGTERM and SIGHUP (`cleanup_on_termination`)."""

import contextlib
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

try:  # the folder locks of `staged_folder`
    import fcntl
except ImportError:  # pragma: no cover - not a POSIX system
    fcntl = None

#: The suffix of the temporary files of `atomic_write` (``.NAME.XXXXXXXX`` + this).
TMP_SUFFIX = ".jaxcmsd-tmp"

#: A temporary file of a destination older than this (seconds) is left over from a
#: killed write, and the next write to that destination removes it.
STALE_TMP_SECONDS = 600.0

# Signals whose default action ends the process: during a write they first remove
# the temporary file. SIGINT is Python's KeyboardInterrupt, an exception already.
_CLEANUP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)
)
_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    # Linux says it without changing it; elsewhere os.umask can only be read by
    # setting it, briefly, for the whole process (hence the lock among our writes).
    with contextlib.suppress(OSError, ValueError, IndexError):
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    with _UMASK_LOCK:
        mask = os.umask(0o077)
        os.umask(mask)
    return mask


def _new_file_mode(path: Path) -> int:
    """The mode `atomic_write` gives `path`: its own if it exists (a regular file),
    else that of ``open(path, "w")``."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return 0o666 & ~_umask()
    return stat.S_IMODE(st.st_mode) if stat.S_ISREG(st.st_mode) else 0o666 & ~_umask()


def _tmp_pattern(path: Path) -> re.Pattern:
    # tempfile.mkstemp's names: 8 characters of [a-z0-9_] between prefix and suffix.
    return re.compile(
        re.escape(f".{path.name}.") + r"[a-z0-9_]{8}" + re.escape(TMP_SUFFIX)
    )


def _remove_stale_tmp(path: Path) -> None:
    """Remove the temporary files (and `write_together`'s staging folders) of
    `path` left by writes killed long ago."""
    pattern = _tmp_pattern(path)
    cutoff = time.time() - STALE_TMP_SECONDS
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return
    for entry in entries:
        if not pattern.fullmatch(entry.name):
            continue
        with contextlib.suppress(OSError):
            if entry.stat(follow_symlinks=False).st_mtime >= cutoff:
                continue
            if entry.is_dir(follow_symlinks=False):
                if not _in_use(entry.path):
                    shutil.rmtree(entry.path)
            elif entry.is_file(follow_symlinks=False):
                os.unlink(entry.path)


def _in_use(folder: str) -> bool:
    """Whether a staging folder is held by a live run (`staged_folder` holds a
    shared `flock` on it for as long as it runs, however long its work takes)."""
    if fcntl is None:  # pragma: no cover - not a POSIX system: age alone decides
        return False
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # (releases the probe's lock too)
    return False


class _Signalled(BaseException):
    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def cleanup_on_termination() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP, where they would end the process (their
    handler is the default), raise an exception (a `BaseException`, as
    ``KeyboardInterrupt`` is) in the main thread, so that the block's ``finally`` and
    ``except BaseException`` clauses run and can remove temporary files; after the
    block the default handlers are back and a caught signal is re-delivered, so the
    process ends as it would have. A handler of the application's own is left alone
    (it runs as usual; if it raises, the block cleans up on that exception). Every
    write of this module runs in one; `jaxcmsd reproduce` runs in one too (its
    staging folder). Outside the main thread it does nothing.

    **Returns:** a context manager (``with cleanup_on_termination(): ...``); its
    value is `None`.

    **Raises:** inside the block, an exception of jaxcmsd's own (a
    `BaseException`, not an `Exception`) at a SIGTERM or SIGHUP, which the block
    should let pass (clean up in ``finally``, re-raise from ``except
    BaseException``): the context catches it at the block's end and re-delivers
    the signal, so the process ends; `InterruptedError` if the process survives
    that (the signal blocked).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}

    def handler(signum, frame):
        raise _Signalled(signum)

    for signum in _CLEANUP_SIGNALS:
        if signal.getsignal(signum) is not signal.SIG_DFL:
            continue  # ignored, or the application's own handler: left as it is
        with contextlib.suppress(OSError, ValueError):
            old[signum] = signal.signal(signum, handler)
    caught = None
    try:
        yield
    except _Signalled as e:
        caught = e.signum
    finally:
        for signum, previous in old.items():
            signal.signal(signum, previous)
    if caught is not None:
        # The default action: the process ends as it would have without us.
        os.kill(os.getpid(), caught)
        raise InterruptedError(f"interrupted by signal {caught}")


def _tmp_beside(path: Path, created: list) -> str:
    """A new, empty temporary file beside `path` (its mode set as `path`'s will be),
    appended to `created` as soon as it exists (so that a signal arriving in
    between cannot leak it)."""
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX
    )
    created.append(tmp)
    try:
        os.fchmod(fd, _new_file_mode(path))
    finally:
        os.close(fd)
    return tmp


def _remove(paths) -> None:
    for p in paths:
        with contextlib.suppress(OSError):
            if os.path.isdir(p) and not os.path.islink(p):
                shutil.rmtree(p)
            else:
                os.unlink(p)


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[BinaryIO], object]
) -> Path:
    """Write a file by `write(f)` (binary) to a temporary name beside `path`, fsync,
    then move it into place (`os.replace`): never a half-written file, no temporary
    file left after an exception or SIGTERM, permissions as ``open(path, "w")`` (an
    overwritten file keeps its mode). See the module's docstring.

    **Returns:** `path`. **Raises:** `OSError` if it cannot be written; whatever
    `write` raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_tmp(path)
    created = []
    with cleanup_on_termination():
        try:
            tmp = _tmp_beside(path, created)
            with open(tmp, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            _remove(created)
            raise
    return path


def write_together(
    writes: Iterable[tuple[str | os.PathLike[str], Callable[[str], object]]],
) -> list[Path]:
    """Write several files, all or none: ``writes`` is a sequence of
    ``(path, save)``, where ``save(tmp_path)`` writes a file (e.g.
    ``lambda p: save_json(p, obj)``). Each is written into a private staging folder
    beside its `path` (``.NAME.XXXXXXXX.jaxcmsd-tmp/``, created by `tempfile.mkdtemp`:
    exclusive, mode 0700, so nobody can plant a link in it); only once all of them
    are written are they moved into place, so a failure in any leaves none of them,
    and the existing files untouched. (The moves are renames within each folder; if
    one of those fails, e.g. the folder's permissions changed meanwhile, the files
    moved before it stay.) The staging folders are removed; after a SIGKILL, by the
    next write to the same destination, as `atomic_write`'s temporary files are.

    **Returns:** the paths. **Raises:** what a `save` raises; `OSError`."""
    writes = [(Path(p), save) for p, save in writes]
    created, staged = [], []
    with cleanup_on_termination():
        try:
            for path, save in writes:
                path.parent.mkdir(parents=True, exist_ok=True)
                _remove_stale_tmp(path)
                folder = tempfile.mkdtemp(
                    dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX
                )
                created.append(folder)
                tmp = os.path.join(folder, path.name)
                save(tmp)
                os.chmod(tmp, _new_file_mode(path))
                staged.append(tmp)
            for (path, _), tmp in zip(writes, staged):
                os.replace(tmp, path)
        except BaseException:
            _remove(created)
            raise
        _remove(created)
    return [p for p, _ in writes]


@contextlib.contextmanager
def staged_folder(folder: str | os.PathLike[str], marker: str) -> Iterator[Path]:
    """Write one run's set of files into `folder` so that it holds, at every moment,
    either the previous complete run or the new one, or is clearly unfinished.

    The block writes its files into a private staging folder inside `folder` (the
    context's value; ``.MARKER.XXXXXXXX.jaxcmsd-tmp/``, removed afterwards). Only when
    the block ends without an exception (Ctrl-C, SIGTERM and SIGHUP included, see
    `cleanup_on_termination`) are the files moved into `folder`: first the old
    `marker` is removed, so that from then on the folder says it is unfinished, then
    every other file is moved in, and `marker` last. `marker` (e.g. ``report.json``)
    is therefore the sign of a complete run: a folder without it is unfinished. An
    error or a signal before that leaves the previous run untouched; files of the
    folder that the run does not write are left alone. Two runs moving their files
    into one folder at once take turns (an exclusive `flock` on the folder, where
    the system has it). A file moved over an existing one keeps that file's mode.
    After a SIGKILL the staging folder is removed by a later run once it is
    `STALE_TMP_SECONDS` old; a live run's never is, however long its work takes
    (it holds a shared `flock` on its staging folder).

    **Arguments:** `folder` (created if missing); `marker`, the name of a file the
    block must write (the one that appears in `folder` last).

    **Example:**

    ```python
    import numpy as np
    from jaxcmsd.io import save_json, save_npz, staged_folder

    with staged_folder("results", "report.json") as staging:
        save_npz(staging / "data.npz", {"x": np.arange(3.0)})
        save_json(staging / "report.json", {"n": 3})  # written last: the run is whole
    ```

    **Raises:** `ValueError` if the block wrote no `marker` or wrote a sub-folder;
    `OSError` if the files cannot be moved (then `folder` is left unfinished).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _remove_stale_tmp(folder / marker)
    with cleanup_on_termination():
        created = []
        try:
            created.append(
                tempfile.mkdtemp(dir=folder, prefix=f".{marker}.", suffix=TMP_SUFFIX)
            )
            staging = Path(created[0])
            with _flock(staging, exclusive=False):  # never stale while this run lives
                yield staging
                _move_in(staging, folder, marker)
        finally:
            _remove(created)


@contextlib.contextmanager
def _flock(folder: Path, exclusive: bool):
    """An exclusive or shared `flock` on `folder` for the block (nothing where the
    system has no `flock`). Exclusive: runs moving files into one folder take turns
    (`_move_in`); shared: a live run's staging folder (see `_in_use`)."""
    if fcntl is None:  # pragma: no cover - not a POSIX system
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        yield
    finally:
        os.close(fd)  # releases the lock


def _move_in(staging: Path, folder: Path, marker: str) -> None:
    names = sorted(os.listdir(staging))
    if marker not in names:
        raise ValueError(f"{folder}: the run wrote no {marker}")
    if any(os.path.isdir(staging / n) for n in names):
        raise ValueError(f"{folder}: a staged run holds files only, not folders")
    with _flock(folder, exclusive=True):
        with contextlib.suppress(FileNotFoundError):
            os.unlink(folder / marker)  # from here on: unfinished
        for name in [n for n in names if n != marker] + [marker]:
            with contextlib.suppress(FileNotFoundError):
                st = os.stat(folder / name)
                if stat.S_ISREG(st.st_mode):
                    os.chmod(staging / name, stat.S_IMODE(st.st_mode))
            os.replace(staging / name, folder / name)
        with contextlib.suppress(OSError):  # the renames themselves on disk
            fd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
