"""Checkpoints of long runs (`tune_qr`, `sweep`, `stream_sweep`): their progress in a
directory, written atomically, so that a run killed at any moment (even by SIGKILL)
and started again with the same arguments continues where it stopped.

**Format.** A checkpoint is one `.npz` per record, written by `jaxcmsd.io.save_npz`
(a temporary file, fsync, then an atomic rename: a reader sees the old record or
the new one, never half of one), with a JSON header holding the kind of run, a
*fingerprint* of its arguments and the record's own metadata. Pytrees (weights,
optimizer states) are stored as their leaves ``leaf_0 .. leaf_{L-1}``; loading
rebuilds them on the structure the resumed run makes from its own arguments, and
refuses a record whose leaves do not fit it.

**Fingerprint.** A SHA-256 over everything that determines the result: array
contents (bytes, shape, dtype), pytree structures (without memory addresses),
numbers and strings, and for functions their qualified names, bytecode and
constants, what their closures and defaults hold (which is where optax keeps an
optimizer's hyperparameters: ``adam(0.1)`` and ``adam(0.2)`` differ) and the
module-level values they read. A checkpoint written for other arguments is refused
with a `ValueError` naming the directory. What functions they call compute is seen
only by name: use a new directory after changing a library or helper's code.
"""

import functools
import hashlib
import re
import types
from pathlib import Path

import jax
import numpy as np

from .io import load_npz, save_npz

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


def fingerprint(*parts) -> str:
    """The SHA-256 (hex) of `parts` (see the module docstring)."""
    h = hashlib.sha256()
    _feed(h, parts, 0, set())
    return h.hexdigest()


class Checkpoint:
    """A run's checkpoint directory: records `name.npz` of one kind of run with one
    fingerprint.

    **Arguments:** `directory` (created if missing); `kind`, e.g. ``"tune_qr"``;
    `key`, the run's `fingerprint`.
    """

    def __init__(self, directory, kind: str, key: str):
        self.directory = Path(directory)
        self.kind, self.key = kind, key
        if self.directory.exists() and not self.directory.is_dir():
            raise ValueError(f"checkpoint_dir {self.directory} is not a directory")
        self.directory.mkdir(parents=True, exist_ok=True)

    def path(self, name: str) -> Path:
        return self.directory / f"{name}.npz"

    def save(self, name: str, arrays: dict, meta: dict | None = None) -> Path:
        """Write record `name` atomically."""
        header = {"kind": self.kind, "fingerprint": self.key, "meta": meta or {}}
        return save_npz(self.path(name), arrays, header)

    def load(self, name: str):
        """Record `name` as `(arrays, meta)`, or `None` if there is none.

        **Raises:** `ValueError` if it belongs to another kind of run or to other
        arguments, or cannot be read."""
        path = self.path(name)
        if not path.exists():
            return None
        arrays, header = load_npz(path)
        meta = header.get("meta", {})
        kind = meta.get("kind") if isinstance(meta, dict) else None
        if kind != self.kind:
            raise ValueError(
                f"checkpoint_dir {self.directory}: {path.name} is not a {self.kind} "
                f"checkpoint (it is {kind!r}); use another directory"
            )
        if meta.get("fingerprint") != self.key:
            raise ValueError(
                f"checkpoint_dir {self.directory} holds a {self.kind} checkpoint of "
                f"other arguments (fingerprint {str(meta.get('fingerprint'))[:12]}, "
                f"these arguments {self.key[:12]}); resume with the same arguments, "
                "or use another directory (or delete this one) to start afresh"
            )
        return arrays, meta.get("meta", {})


def tree_arrays(tree, prefix: str) -> dict:
    """The leaves of `tree` as arrays named ``{prefix}{i}``."""
    out = {}
    for i, leaf in enumerate(jax.tree.leaves(tree)):
        if _is_key(leaf):
            leaf = jax.random.key_data(leaf)
        out[f"{prefix}{i}"] = np.asarray(leaf)
    return out


def tree_from(arrays: dict, prefix: str, like, what: str):
    """`like`'s structure with the leaves ``{prefix}{i}`` of `arrays` (each of the
    shape and dtype of `like`'s leaf; `ValueError` otherwise)."""
    leaves, treedef = jax.tree.flatten(like)
    names = [f"{prefix}{i}" for i in range(len(leaves))]
    stored = sorted(
        k for k in arrays if k.startswith(prefix) and k[len(prefix) :].isdigit()
    )
    if len(stored) != len(leaves):
        raise ValueError(
            f"{what}: the checkpoint has {len(stored)} leaves, the run {len(leaves)}"
        )
    out = []
    for name, leaf in zip(names, leaves):
        a = arrays[name]
        ref = np.asarray(jax.random.key_data(leaf) if _is_key(leaf) else leaf)
        if a.shape != ref.shape or a.dtype != ref.dtype:
            raise ValueError(
                f"{what}: checkpoint leaf {name} is {a.dtype}{list(a.shape)}, the run "
                f"needs {ref.dtype}{list(ref.shape)}"
            )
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
