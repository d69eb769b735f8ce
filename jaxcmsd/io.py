"""Safe files: atomic writes, NumPy archives without pickle, JSON (public:
`jaxcmsd.io`, for applications that write their own files the same way).

Every file is written to a temporary name in the destination folder and moved into
place with `os.replace`, so an interrupted run never leaves a half-written file under
the final name.
"""

import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ._version import __version__

FORMAT_KEY = "__jaxcmsd__"


def atomic_write(path: Path, write) -> Path:
    """Write a file by `write(f)` (binary) to a temporary name beside `path`, fsync,
    then move it into place (`os.replace`): never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_npz(path, arrays: dict, meta: dict | None = None) -> Path:
    """Write `arrays` (name -> array) to a compressed `.npz`, atomically.

    `meta` (JSON-serialisable) is stored as a JSON string under ``__jaxcmsd__``
    together with the library version, so the file loads without pickle.
    """
    if FORMAT_KEY in arrays:
        raise ValueError(f"{FORMAT_KEY!r} is a reserved array name")
    header = json.dumps({"version": __version__, "meta": meta or {}})
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    payload[FORMAT_KEY] = np.asarray(header)
    return atomic_write(path, lambda f: np.savez_compressed(f, **payload))


def load_npz(path) -> tuple[dict, dict]:
    """Read a file written by `save_npz`: returns `(arrays, header)`.

    **Arguments:** `path`, the file.

    **Returns:** `(arrays, header)`: the arrays (name -> NumPy array) and the header,
    a dict with `version` and `meta`.

    **Raises:** `ValueError`, with a message starting with `path`, if the file is
    missing, unreadable (not an archive, truncated, corrupt, or holding pickled
    objects), has no jaxcmsd header, or has a malformed one.
    """
    if Path(path).is_dir():
        raise ValueError(f"{path}: a folder, not a file")
    if not Path(path).is_file():
        raise ValueError(f"{path}: no such file")
    try:
        f = np.load(path, allow_pickle=False)
        if not isinstance(f, np.lib.npyio.NpzFile):
            raise ValueError("a single .npy array, not an .npz archive")
        with f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise ValueError(f"{path}: not a readable .npz file ({e})") from None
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


def save_json(path, obj) -> Path:
    """Write `obj` as indented JSON, atomically (NaN/inf are refused)."""
    text = json.dumps(obj, indent=2, allow_nan=False, sort_keys=False) + "\n"
    return atomic_write(path, lambda f: f.write(text.encode()))
