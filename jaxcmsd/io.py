"""Safe files: atomic writes, NumPy archives without pickle, JSON (public:
`jaxcmsd.io`, for applications that write their own files the same way).

What every write guarantees:

- **Atomic.** A file is written to a temporary name beside it,
  ``.NAME.XXXXXXXX.jaxcmsd-tmp``, fsynced and moved into place with `os.replace`, so
  an interrupted run never leaves a half-written file under the final name.
- **No leftovers.** An exception (``KeyboardInterrupt`` from Ctrl-C included), and
  SIGTERM or SIGHUP arriving during the write (in the main thread, where their
  handler is the default one), remove the temporary file; the signal is then
  re-delivered, so the process ends as it would have. A handler the application
  installed is left in place: it runs, and the write completes (or cleans up, if
  the handler raises). Nothing can clean up after SIGKILL or a power cut: the next
  write to the same destination removes that destination's temporary files (and
  staging folders) older than `STALE_TMP_SECONDS` (younger ones may belong to a
  write still running).
- **Permissions as ``open(path, "w")``**: a new file gets ``0o666 & ~umask``; a file
  that is overwritten keeps its mode (as editors do).
- **Several files together** (`write_together`): all are written into private
  staging folders first and moved into place only when every one of them was
  written, so a failure leaves none of them (and an existing file keeps its old
  content).

What every read guarantees (`read_npz`, `load_npz`): no pickle, and no archive is
decompressed beyond `max_file_bytes()` (1 GiB by default, or the environment
variable ``JAXCMSD_MAX_FILE_BYTES``, or the `max_bytes` argument): the sizes in the
zip directory and each array's ``.npy`` header (shape, dtype) are checked before
anything is allocated.
"""

import errno
import json
import os
import re
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import ArrayLike, Shaped

# The writes (`atomic_write`, `write_together`, `staged_folder`,
# `cleanup_on_termination`) live in `_atomic`; this module is their public face.
from ._atomic import (
    STALE_TMP_SECONDS,
    TMP_SUFFIX,
    atomic_write,
    cleanup_on_termination,
    staged_folder,
    write_together,
)
from ._version import __version__

__all__ = [
    "DECIMAL",
    "DIGITS",
    "EXCERPT_CHARS",
    "FORMAT_KEY",
    "MAX_FILE_BYTES",
    "MAX_FILE_BYTES_ENV",
    "STALE_TMP_SECONDS",
    "TMP_SUFFIX",
    "atomic_write",
    "check_folder_writable",
    "check_readable",
    "check_writable",
    "cleanup_on_termination",
    "excerpt",
    "load_npz",
    "max_file_bytes",
    "read_npz",
    "save_json",
    "save_npz",
    "staged_folder",
    "write_together",
]

#: The name of the array that holds the JSON header (library version and metadata)
#: of every archive `save_npz` writes; `load_npz` refuses an archive without it (not
#: a jaxcmsd file).
FORMAT_KEY = "__jaxcmsd__"

#: The default ceiling of `read_npz`: the uncompressed bytes of one archive.
MAX_FILE_BYTES = 1 << 30

#: The environment variable that replaces `MAX_FILE_BYTES` (a number of bytes).
MAX_FILE_BYTES_ENV = "JAXCMSD_MAX_FILE_BYTES"

#: A decimal number as people write it, the one rule of every reader of numbers
#: (CSV cells, the command line's options): an optional sign, digits with an optional
#: fraction (or a fraction alone), an optional exponent, e.g. ``1.5``, ``-2e-3``,
#: ``.5``. Python's `float` also takes ``1_0``, ``inf``, ``nan``, `` 1 `` and non-ASCII
#: digits; this does not. Its parts never compete for the same digits, and they are
#: possessive (Python 3.11: a run of digits once taken is never given back), so a
#: match, or its failure, is one pass over the text (``\d+\.?\d*`` would try every
#: split of ``111...1x`` between its two runs of digits: quadratic).
DECIMAL = re.compile(r"[+-]?+(?:\d++(?:\.\d*+)?+|\.\d++)(?:[eE][+-]?+\d++)?+", re.ASCII)

#: A count as people write it: decimal digits only (no sign, ``_``, space or ``e``).
DIGITS = re.compile(r"[0-9]+", re.ASCII)

#: The most characters of a value that `excerpt` shows in a message.
EXCERPT_CHARS = 80


def excerpt(value: object, limit: int = EXCERPT_CHARS, *, quoted: bool = True) -> str:
    """`repr(value)` (`str(value)` if not `quoted`) for an error message, at most
    about `limit` characters: a longer one shows its start and its end, with its
    length between, so that a message about a 50 MB cell or a header of a million
    names stays one readable line.

    **Arguments:** `value`, usually a string from a file or the command line;
    `limit`, the characters to keep (>= 20); `quoted`, whether to quote it.

    **Returns:** a string, e.g. ``'1111111111…(20,001 characters)…1111111111x'``.
    """
    text = repr(value) if quoted else str(value)
    if len(text) <= limit:
        return text
    keep = max(limit - 30, 10) // 2
    length = len(value) if isinstance(value, str) else len(text)
    return f"{text[:keep]}…({length:,} characters)…{text[-keep:]}"


def max_file_bytes(max_bytes: int | None = None) -> int:
    """The size ceiling of `read_npz`: `max_bytes` if given, else the environment
    variable ``JAXCMSD_MAX_FILE_BYTES``, else `MAX_FILE_BYTES` (1 GiB).

    **Arguments:**

    - `max_bytes`: a ceiling in bytes, a positive int; `None` (default) for the
      environment's or the default one.

    **Returns:** the ceiling in bytes, a positive int (an environment value of more
    than 18 digits is taken as ``2**63 - 1``).

    **Raises:** `ValueError` for a ceiling that is not a positive integer: a
    `max_bytes` that is not a positive int (a `bool` included), or an environment
    value that is not decimal digits only (``1_000``, ``1e6`` and signs are
    refused) or is zero."""
    source = "max_bytes"
    if max_bytes is None:
        text = os.environ.get(MAX_FILE_BYTES_ENV)
        if text is None:
            return MAX_FILE_BYTES
        source = MAX_FILE_BYTES_ENV
        if not DIGITS.fullmatch(text):
            # As every count of the command line: digits only (not "1_000", "1e6").
            raise ValueError(
                f"{MAX_FILE_BYTES_ENV}={excerpt(text)}: expected a number of bytes in "
                "decimal digits, e.g. 1073741824"
            )
        # More than 18 digits is past any file (and int() refuses over 4300).
        digits = text.lstrip("0") or "0"
        max_bytes = int(digits) if len(digits) <= 18 else 2**63 - 1
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 1:
        raise ValueError(f"{source} must be a positive int, got {max_bytes!r}")
    return max_bytes


def check_writable(path: str | os.PathLike[str]) -> Path:
    """Check, before any work, that `path` can be written by `atomic_write`: it is not
    a folder nor a special file, and its folder (or the nearest existing one above it,
    which `atomic_write` would create the rest under) takes a new file. Creates
    nothing that stays.

    **Returns:** `path`. **Raises:** `OSError` (with `strerror`) if it cannot be."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(21, "is a folder; give a file name", str(path))
    if path.exists() and not path.is_file():
        raise OSError(22, "exists and is not a regular file", str(path))
    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise NotADirectoryError(20, f"{parent} is not a folder", str(path))
    if parent != path.parent:  # the folders would be created: only ask the OS
        if not os.access(parent, os.W_OK | os.X_OK):
            raise PermissionError(13, f"cannot create folders in {parent}", str(path))
        return path
    # Try it: os.access ignores read-only mounts for root, and ACLs.
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    os.close(fd)
    os.unlink(tmp)
    return path


def check_readable(path: str | os.PathLike[str]) -> Path:
    """Check that `path` names a regular file that can be read (following symlinks),
    before it is opened: a FIFO would block its reader and a device could be read
    forever.

    **Returns:** `path` as a `Path`. **Raises:** `ValueError`, with a message starting
    with `path`: no such file (a dangling symlink included), a folder, or not a
    regular file (saying which kind: a FIFO, a character or block device, a
    socket)."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    if stat.S_ISDIR(mode):
        raise ValueError(f"{path}: a folder, not a file")
    if not stat.S_ISREG(mode):
        kind = next(
            (
                name
                for test, name in (
                    (stat.S_ISFIFO, "a FIFO (named pipe)"),
                    (stat.S_ISCHR, "a character device"),
                    (stat.S_ISBLK, "a block device"),
                    (stat.S_ISSOCK, "a socket"),
                )
                if test(mode)
            ),
            "a special file",
        )
        raise ValueError(f"{path}: not a regular file but {kind}; give a file")
    return path


def check_folder_writable(path: str | os.PathLike[str]) -> Path:
    """Check, before any work, that `path` is a folder, or one that can be made, in
    which new files can be written: not an empty path (which would silently mean the
    current folder), not a file nor under one, not through a symbolic link that
    leads nowhere, and a new file can be created in it or, if it is missing, in the
    nearest folder above it that exists (tried, as `check_writable` does: `os.access`
    does not see every read-only mount). Creates nothing that stays.

    **Returns:** `path` as a `Path`. **Raises:** `ValueError` for an empty path;
    `OSError` otherwise, whose `strerror` says what is wrong (e.g. ``"... is a file,
    not a folder"``, ``"cannot write there (Read-only file system)"``)."""
    if os.fspath(path) == "":
        raise ValueError("an empty path; give a folder ('.' for the current one)")
    path = Path(path)
    above = path
    while not above.exists():
        if above.is_symlink():
            link = "a symbolic link" if above == path else f"{above} is a symbolic link"
            try:
                os.stat(above)
            except OSError as e:
                if e.errno == errno.ELOOP:
                    raise OSError(
                        e.errno, f"{link} in a loop of symbolic links", str(path)
                    ) from None
            raise FileNotFoundError(
                2, f"{link} to {os.readlink(above)}, which does not exist", str(path)
            )
        if above.parent == above:
            break
        above = above.parent
    if not above.is_dir():
        where = "is a file" if above == path else f"{above} is a file"
        raise NotADirectoryError(20, f"{where}, not a folder", str(path))
    try:
        check_writable(above / ".jaxcmsd-write-test")
    except OSError as e:
        raise OSError(e.errno, f"cannot write there ({e.strerror or e})", str(path))
    return path


def save_npz(
    path: str | os.PathLike[str],
    arrays: Mapping[str, Shaped[ArrayLike, "..."]],
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write `arrays` (name -> array) to a compressed `.npz`, atomically.

    `meta` (JSON-serialisable) is stored as a JSON string under ``__jaxcmsd__``
    together with the library version, so the file loads without pickle.

    **Arguments:**

    - `path`: the file, written as named (no ``.npz`` is appended); missing
      folders are created.
    - `arrays`: name -> array (NumPy, JAX or anything `np.asarray` takes, of any
      shape); the names are those `load_npz` returns. Keep them numeric: an array
      of Python objects would be pickled, and [`jaxcmsd.io.load_npz`][] refuses
      such a file.
    - `meta`: a JSON-serialisable dict, or `None` for ``{}``; it comes back as
      ``header["meta"]`` from `load_npz`.

    **Returns:** `path` as a `Path`.

    **Raises:** `ValueError` for an array named ``__jaxcmsd__`` (`FORMAT_KEY`, the
    header's name); `TypeError` (from `json`) for a `meta` that is not
    JSON-serialisable; `OSError` if the file cannot be written (as
    [`jaxcmsd.io.atomic_write`][]).
    """
    if FORMAT_KEY in arrays:
        raise ValueError(f"{FORMAT_KEY!r} is a reserved array name")
    header = json.dumps({"version": __version__, "meta": meta or {}})
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    payload[FORMAT_KEY] = np.asarray(header)
    return atomic_write(path, lambda f: np.savez_compressed(f, **payload))


def _npy_header(f) -> tuple[tuple, np.dtype]:
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f".npy format version {version} is not supported")
    return shape, dtype


def read_npz(
    path: str | os.PathLike[str], *, max_bytes: int | None = None
) -> dict[str, Shaped[np.ndarray, "..."]]:
    """The arrays of any `.npz` archive, without pickle and within a size ceiling.

    Before anything is decompressed into memory, the archive's members are checked:
    their uncompressed sizes (zip directory) add up to at most `max_bytes`
    (`max_file_bytes`: 1 GiB unless ``JAXCMSD_MAX_FILE_BYTES`` says otherwise), and
    each ``.npy`` header's shape and dtype fit its member and hold no objects.

    **Arguments:** `path`; `max_bytes` (optional) the ceiling in bytes.

    **Returns:** a dict, name -> NumPy array.

    **Raises:** `ValueError`, with a message starting with `path`, if the file is
    missing, a folder, not an .npz archive (not a zip file), too large, truncated or
    corrupt, or holds pickled (object) data.
    """
    limit = max_file_bytes(max_bytes)
    check_readable(path)
    if not zipfile.is_zipfile(path):
        raise ValueError(
            f"{path}: not a readable .npz file: not an .npz archive (not a zip file)"
        )
    try:
        with zipfile.ZipFile(path) as z:
            members = z.infolist()
            total = sum(info.file_size for info in members)
            if total > limit:
                raise ValueError(
                    f"its arrays would take {total} bytes uncompressed, more than the "
                    f"limit of {limit} bytes (raise it with {MAX_FILE_BYTES_ENV})"
                )
            for info in members:
                if not info.filename.endswith(".npy"):
                    raise ValueError(f"member {info.filename!r} is not an .npy array")
                with z.open(info) as member:
                    shape, dtype = _npy_header(member)
                    if dtype.hasobject:
                        raise ValueError(
                            f"array {info.filename[:-4]!r} holds pickled (object) data"
                        )
                    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
                    if nbytes > info.file_size:
                        raise ValueError(
                            f"array {info.filename[:-4]!r} claims shape {shape} of "
                            f"{dtype} ({nbytes} bytes) in a member of "
                            f"{info.file_size} bytes: truncated or corrupt"
                        )
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (
        OSError,
        ValueError,
        EOFError,
        zipfile.BadZipFile,
        zlib.error,
        # A damaged zip directory can claim an unknown method or encryption.
        NotImplementedError,
        RuntimeError,
    ) as e:
        raise ValueError(f"{path}: not a readable .npz file ({e})") from None


def load_npz(
    path: str | os.PathLike[str], *, max_bytes: int | None = None
) -> tuple[dict[str, Shaped[np.ndarray, "..."]], dict[str, Any]]:
    """Read a file written by `save_npz`: returns `(arrays, header)`.

    **Arguments:** `path`, the file; `max_bytes` as `read_npz`.

    **Returns:** `(arrays, header)`: the arrays (name -> NumPy array) and the header,
    a dict with `version` and `meta`.

    **Raises:** `ValueError`, with a message starting with `path`, if the file is
    missing, unreadable (see `read_npz`: not an archive, too large, truncated,
    corrupt, or holding pickled objects), has no jaxcmsd header, or has a malformed
    one.
    """
    arrays = read_npz(path, max_bytes=max_bytes)
    if FORMAT_KEY not in arrays:
        raise ValueError(f"{path}: not a jaxcmsd file (no {FORMAT_KEY} header)")
    raw = arrays.pop(FORMAT_KEY)
    try:
        if raw.shape != () or raw.dtype.kind != "U":
            raise ValueError(f"a {raw.dtype} array of shape {raw.shape}")
        header = json.loads(str(raw))
        if not isinstance(header, dict) or not {"version", "meta"} <= set(header):
            raise ValueError("not an object with 'version' and 'meta'")
    except ValueError as e:
        raise ValueError(f"{path}: malformed {FORMAT_KEY} header ({e})") from None
    return arrays, header


def save_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write `obj` as indented JSON, atomically (NaN/inf are refused).

    **Arguments:**

    - `path`: the file; missing folders are created.
    - `obj`: JSON-serialisable data (dicts, lists, strings, numbers, bools,
      `None`; not NumPy arrays, nor most NumPy scalars: convert them with
      ``tolist()`` first). Dict keys keep their order.

    **Returns:** `path` as a `Path`. The JSON is indented by 2, with a final
    newline.

    **Raises:** `ValueError` for a NaN or infinite float in `obj`; `TypeError` for
    an object JSON cannot hold; `OSError` if the file cannot be written (as
    [`jaxcmsd.io.atomic_write`][]). Nothing is written when it raises.
    """
    text = json.dumps(obj, indent=2, allow_nan=False, sort_keys=False) + "\n"
    return atomic_write(path, lambda f: f.write(text.encode()))
