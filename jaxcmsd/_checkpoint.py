"""Checkpoints of long runs (`tune_qr`, `sweep`, `stream_sweep`): their progress in a
directory, written atomically, so that a run killed at any moment (even by SIGKILL)
and started again with the same arguments continues where it stopped.

**Format.** A checkpoint is one `.npz` per record, written by `jaxcmsd.io.save_npz`
(a temporary file, fsync, then an atomic rename: a reader sees the old record or
the new one, never half of one), with a JSON header holding the kind of run, a
*fingerprint* of its arguments, the record's name, its own metadata and a SHA-256
checksum over all of these and the arrays (names, dtypes, shapes and bytes). Pytrees
(weights, optimizer states) are stored as their leaves ``leaf_0 .. leaf_{L-1}``;
loading rebuilds them on the structure the resumed run makes from its own arguments.

**Verification.** Nothing in a record is trusted: `Checkpoint.load` refuses a record
of another kind of run, of other arguments, under another name (a renamed or swapped
file), without a checksum or whose checksum does not fit its content; the run that
loads it then checks the content against what it expects there (`mismatch`: exactly
the arrays of the shapes and dtypes it would write; and its own checks of the
values and the metadata: the position of a block, finiteness, counts). Every refusal
is a one-line `ValueError` naming the file.

**Fingerprint.** A SHA-256 over everything that determines the result: array
contents (bytes, shape, dtype), pytree structures (without memory addresses),
numbers and strings, and for functions their qualified names, bytecode and
constants, what their closures and defaults hold (which is where optax keeps an
optimizer's hyperparameters: ``adam(0.1)`` and ``adam(0.2)`` differ) and the
module-level values they read. A checkpoint written for other arguments is refused
with a `ValueError` naming the directory and the file. What functions they call
compute is seen only by name: use a new directory after changing a library or
helper's code.
"""

import functools
import hashlib
import json
import os
import re
import types
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jaxtyping import PyTree

from .io import check_folder_writable, load_npz, save_npz

_MAX_DEPTH = 64


def _feed(h, obj, depth: int, seen: set) -> None:
    if depth > _MAX_DEPTH:
        h.update(b"<deep>")
        return
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        h.update(repr((type(obj).__name__, obj)).encode())
        return
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        if _is_key(obj):
            obj = jax.random.key_data(obj)
        a = np.asarray(obj)
        h.update(repr((a.shape, a.dtype.str)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
        return
    if id(obj) in seen:
        h.update(b"<seen>")
        return
    seen = seen | {id(obj)}
    if isinstance(obj, (type, types.ModuleType)):
        h.update(f"named:{getattr(obj, '__module__', '')}.{obj.__name__}".encode())
        return
    if isinstance(obj, types.MethodType):
        _feed(h, obj.__func__, depth + 1, seen)
        _feed(h, obj.__self__, depth + 1, seen)
        return
    if isinstance(obj, types.FunctionType):
        h.update(f"fn:{obj.__module__}.{obj.__qualname__}".encode())
        _feed_code(h, obj.__code__)
        for cell in obj.__closure__ or ():
            try:
                _feed(h, cell.cell_contents, depth + 1, seen)
            except ValueError:  # an empty cell
                h.update(b"<empty>")
        _feed(h, obj.__defaults__, depth + 1, seen)
        # The module-level values it reads (a seed, a key, a constant); modules,
        # classes and functions among them by name only.
        for name in obj.__code__.co_names:
            if name in obj.__globals__:
                value = obj.__globals__[name]
                if isinstance(value, (types.ModuleType, type, types.FunctionType)):
                    h.update(f"global:{name}:{getattr(value, '__name__', '')}".encode())
                else:
                    h.update(f"global:{name}".encode())
                    _feed(h, value, depth + 1, seen)
        return
    if isinstance(obj, functools.partial):
        _feed(h, (obj.func, obj.args, obj.keywords), depth + 1, seen)
        return
    if isinstance(obj, (list, tuple)) and not hasattr(obj, "_fields"):
        h.update(f"{type(obj).__name__}[{len(obj)}]".encode())
        for x in obj:
            _feed(h, x, depth + 1, seen)
        return
    if isinstance(obj, dict):
        h.update(f"dict[{len(obj)}]".encode())
        for k in sorted(obj, key=repr):
            _feed(h, k, depth + 1, seen)
            _feed(h, obj[k], depth + 1, seen)
        return
    leaves, treedef = jax.tree.flatten(obj)
    if treedef.num_leaves == 1 and leaves and leaves[0] is obj:
        # Not a pytree: its type, and its attributes if it has any.
        h.update(f"obj:{type(obj).__module__}.{type(obj).__qualname__}".encode())
        fields = getattr(obj, "__dict__", None)
        if isinstance(fields, dict) and fields:
            _feed(h, dict(fields), depth + 1, seen)
        return
    # The structure without memory addresses (a static function prints as
    # "<function f at 0x...>", different in every process).
    h.update(f"tree:{_ADDRESS.sub('', str(treedef))}".encode())
    for x in leaves:
        _feed(h, x, depth + 1, seen)


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _feed_code(h, code) -> None:
    """A function's code: its bytecode, constants (nested code too) and names."""
    h.update(code.co_code)
    h.update(repr(code.co_names).encode())
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            _feed_code(h, const)
        else:
            h.update(repr((type(const).__name__, const)).encode())


def fingerprint(*parts: Any) -> str:
    """The SHA-256 (hex) of `parts` (see the module docstring)."""
    h = hashlib.sha256()
    _feed(h, parts, 0, set())
    return h.hexdigest()


def checked_directory(directory, what: str, *, readable_only: bool = False) -> Path:
    """`directory` as a `Path`, created if it is missing, once it is certain that it
    can hold this process's records: not an empty path (which would silently mean
    the current folder), not a file, not under a file, not through a symbolic link
    that leads nowhere, and a new file can be created in it (tried, not asked:
    `os.access` does not see every read-only mount). With `readable_only`, an
    existing folder is taken as it is: its records can be read (a finished run's,
    on a read-only mount), and a write is refused when it comes (`Checkpoint.save`).

    **Raises:** `ValueError` naming `what` (e.g. ``"checkpoint_dir"``) and the path.
    """
    if not isinstance(directory, (str, os.PathLike)):
        raise ValueError(
            f"{what} must be a path (str or os.PathLike), got "
            f"{type(directory).__name__}"
        )
    if readable_only and os.fspath(directory) != "" and Path(directory).is_dir():
        return Path(directory)
    try:
        path = check_folder_writable(directory)
    except ValueError as e:  # an empty path
        raise ValueError(f"{what} is {e}") from None
    except OSError as e:
        raise ValueError(f"{what} {Path(directory)}: {e.strerror or e}") from None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(
            f"{what} {path}: cannot write there ({e.strerror or e})"
        ) from None
    return path


def checksum(kind: str, key: str, name: str, meta: Any, arrays: dict) -> str:
    """The SHA-256 (hex) of a record: its kind, fingerprint, name and metadata (as
    canonical JSON), then every array's name, dtype, shape and C-order bytes, by
    name (each descriptor fixes the byte count that follows it)."""
    h = hashlib.sha256()
    head = json.dumps([kind, key, name, meta], sort_keys=True, separators=(",", ":"))
    h.update(head.encode() + b"\n")
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(json.dumps([k, a.dtype.str, list(a.shape)]).encode() + b"\n")
        h.update(a.tobytes())
    return h.hexdigest()


class Checkpoint:
    """A run's checkpoint directory: records `name.npz` of one kind of run with one
    fingerprint.

    **Arguments:** `directory` (created if missing; `ValueError` for a path that
    cannot hold records, see `checked_directory`); `kind`, e.g. ``"tune_qr"``;
    `key`, the run's `fingerprint`.
    """

    def __init__(self, directory: str | os.PathLike[str], kind: str, key: str):
        self.directory = checked_directory(
            directory, "checkpoint_dir", readable_only=True
        )
        self.kind, self.key = kind, key

    def path(self, name: str) -> Path:
        return self.directory / f"{name}.npz"

    def require_writable(self) -> None:
        """Refuse a folder that takes no new record (tried, as `checked_directory`
        does), before the work whose record it could not keep. Reading a finished
        run's records needs no writes (a read-only mount serves them)."""
        checked_directory(self.directory, "checkpoint_dir")

    def save(self, name: str, arrays: dict, meta: dict | None = None) -> Path:
        """Write record `name` atomically, with its checksum."""
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        meta = meta or {}
        header = {
            "kind": self.kind,
            "fingerprint": self.key,
            "name": name,
            "meta": meta,
            "sha256": checksum(self.kind, self.key, name, meta, arrays),
        }
        try:
            return save_npz(self.path(name), arrays, header)
        except OSError as e:  # e.g. a read-only folder, a full disk
            raise OSError(
                e.errno,
                f"checkpoint_dir {self.directory}: cannot write {name}.npz "
                f"({e.strerror or e})",
            ) from e

    def refused(self, name: str, problem: str) -> ValueError:
        """The error for record `name` that does not fit the run: `problem` says
        what (one line)."""
        return ValueError(
            f"checkpoint_dir {self.directory}: {name}.npz {problem}; delete the file "
            "to recompute what it held (or use another directory)"
        )

    def load(self, name: str) -> tuple[dict[str, np.ndarray], dict] | None:
        """Record `name` as `(arrays, meta)`, or `None` if there is none. The caller
        checks the content against its run (`mismatch`, and its own checks of the
        values and `meta`, raising `refused`).

        **Raises:** `ValueError` naming the file if it cannot be read, belongs to
        another kind of run or to other arguments, is named otherwise (a renamed or
        swapped file), has no checksum or one that does not fit its content."""
        path = self.path(name)
        if not path.exists():
            return None
        try:
            arrays, header = load_npz(path)
        except ValueError as e:
            reason = str(e).removeprefix(f"{path}: ")
            raise self.refused(name, f"cannot be read ({reason})") from None
        record = header.get("meta")
        if not isinstance(record, dict):
            record = {}
        kind = record.get("kind")
        if kind != self.kind:
            raise ValueError(
                f"checkpoint_dir {self.directory}: {path.name} is not a {self.kind} "
                f"checkpoint (it is {kind!r}); use another directory"
            )
        if record.get("fingerprint") != self.key:
            raise ValueError(
                f"checkpoint_dir {self.directory}: {path.name} holds a {self.kind} "
                "checkpoint of other arguments (fingerprint "
                f"{str(record.get('fingerprint'))[:12]}, these arguments "
                f"{self.key[:12]}); resume with the same arguments, or use another "
                "directory (or delete this one) to start afresh"
            )
        stored = record.get("sha256")
        if not isinstance(stored, str):
            raise self.refused(
                name, "has no checksum (written by an older jaxcmsd, or edited)"
            )
        meta = record.get("meta")
        digest = checksum(self.kind, self.key, record.get("name"), meta, arrays)
        if digest != stored:
            raise self.refused(
                name,
                f"does not match its checksum (its content hashes to {digest[:12]}, "
                f"its header says {stored[:12]}): the file was modified or is corrupt",
            )
        if record.get("name") != name:
            raise self.refused(
                name, f"is the record {record.get('name')!r} (a renamed or copied file)"
            )
        if not isinstance(meta, dict):
            raise self.refused(name, "has no metadata object")
        return arrays, meta


def mismatch(arrays: dict, expected: dict) -> str | None:
    """How `arrays` differ from `expected` (name -> anything with `shape` and
    `dtype`, e.g. a `jax.ShapeDtypeStruct`): other names, shapes or dtypes (dtypes
    compared exactly, byte order too); `None` if they do not."""
    if set(arrays) != set(expected):
        missing, extra = (
            sorted(set(expected) - set(arrays)),
            sorted(set(arrays) - set(expected)),
        )
        return (
            f"holds other arrays than this run writes (missing {missing}, extra "
            f"{extra})"
        )
    for k in sorted(expected):
        a, want = arrays[k], expected[k]
        shape, dtype = tuple(want.shape), np.dtype(want.dtype)
        if a.shape != shape or a.dtype != dtype:
            return (
                f"has {k} of {a.dtype.str} {list(a.shape)}, this run writes "
                f"{dtype.str} {list(shape)}"
            )
    return None


def nonfinite(arrays: dict, names: Iterable[str]) -> str | None:
    """Which of the arrays `names` holds values that are not finite, or `None`."""
    for k in names:
        bad = int(np.size(arrays[k]) - np.count_nonzero(np.isfinite(arrays[k])))
        if bad:
            return f"has {k} with {bad} value(s) that are not finite"
    return None


def tree_spec(tree: PyTree, prefix: str) -> dict:
    """The shapes and dtypes `tree_arrays(tree, prefix)` would have (name ->
    `jax.ShapeDtypeStruct`), without copying anything."""
    out = {}
    for i, leaf in enumerate(jax.tree.leaves(tree)):
        if _is_key(leaf):
            leaf = jax.eval_shape(jax.random.key_data, leaf)
        # As `np.asarray` makes it (a Python float is float64 there).
        array = isinstance(leaf, (jax.Array, jax.ShapeDtypeStruct, np.ndarray))
        dtype = leaf.dtype if array else np.asarray(leaf).dtype
        out[f"{prefix}{i}"] = jax.ShapeDtypeStruct(np.shape(leaf), dtype)
    return out


def tree_arrays(tree: PyTree, prefix: str) -> dict:
    """The leaves of `tree` as arrays named ``{prefix}{i}``."""
    out = {}
    for i, leaf in enumerate(jax.tree.leaves(tree)):
        if _is_key(leaf):
            leaf = jax.random.key_data(leaf)
        out[f"{prefix}{i}"] = np.asarray(leaf)
    return out


def tree_from(arrays: dict, prefix: str, like: PyTree) -> PyTree:
    """`like`'s structure with the leaves ``{prefix}{i}`` of `arrays`, which the
    caller has checked against ``tree_spec(like, prefix)`` (`mismatch`)."""
    leaves, treedef = jax.tree.flatten(like)
    out = []
    for i, leaf in enumerate(leaves):
        a = arrays[f"{prefix}{i}"]
        if _is_key(leaf):
            a = jax.random.wrap_key_data(a, impl=jax.random.key_impl(leaf))
        elif isinstance(leaf, jax.Array):
            # Committed only if `leaf` is: a committed array lowers with sharding
            # annotations, a different program (and compilation-cache key) for every
            # jitted function it enters. (`device_put` without a target makes an
            # uncommitted array without a compile, unlike `jnp.asarray`.)
            committed = getattr(leaf, "committed", True)
            a = jax.device_put(a, leaf.sharding if committed else None)
        out.append(a)
    return jax.tree.unflatten(treedef, out)


def _is_key(leaf) -> bool:
    return isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(
        leaf.dtype, jax.dtypes.prng_key
    )
