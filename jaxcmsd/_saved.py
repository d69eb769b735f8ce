"""Saved results: identified models, feedback gains and datasets as self-describing,
checksummed files that the command line and scripts pass to one another.

Each result is one compressed `.npz` archive (no pickle: it loads with
``allow_pickle=False``) written atomically by `jaxcmsd._io.save_npz`. Its JSON header
(the array ``__jaxcmsd__``) holds

- `version`: the jaxcmsd version that wrote it;
- `meta.kind`: `"model"`, `"gains"` or `"dataset"`;
- `meta.config`: the caller's JSON description of what produced it;
- `meta.arrays`: each array's dtype and shape;
- `meta.narx_structure` (a NARX model only): its `jaxcmsd.NARXStructure`, the
  fields `n_outputs`, `n_inputs`, `output_lags`, `input_lags`, `current_input` and
  `terms` (lists of variable indices);
- `meta.sha256`: a SHA-256 over the arrays' names, dtypes, shapes and bytes (and the
  NARX structure, if any), so that a modified or corrupted file is refused rather
  than used.

The rest of the header is not covered by the checksum: it is plain JSON, meant to be
read (`read_header`), and every field in it is checked against the arrays when
loading.
Loading refuses a file written by another jaxcmsd version, since the layout of a
result may change between versions. Round trips are bitwise exact and keep the dtype
(float32 or float64): only those dtypes, and only finite values, are saved or loaded
(an int, bool, float16, complex or string array, or a NaN, is refused, naming the
array).
"""

import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from ._data import Dataset
from ._model import PolynomialModel
from ._narx import NARXModel, NARXStructure
from ._version import __version__
from .io import load_npz, save_npz

KINDS = ("model", "gains", "dataset")
_WHAT = {"model": "a model", "gains": "gains", "dataset": "a dataset"}


@dataclasses.dataclass(frozen=True)
class SavedHeader:
    """The header of a saved result, as `read_header` returns it.

    **Fields:**

    - `kind`: `"model"`, `"gains"` or `"dataset"`.
    - `version`: the jaxcmsd version that wrote the file.
    - `config`: the JSON-serialisable dict given when it was saved (`{}` if none).
    - `arrays`: array name -> `(dtype, shape)`, e.g. ``{"A1": ("<f8", (4, 4))}``.
    - `sha256`: the checksum of the arrays (hex).
    - `narx_structure`: for a saved `NARXModel`, its structure's fields (a dict;
      `terms` as lists), else `None`.
    """

    kind: str
    version: str
    config: dict[str, Any]
    arrays: dict[str, tuple[str, tuple[int, ...]]]
    sha256: str
    narx_structure: dict[str, Any] | None = None


def _digest(arrays: dict, structure: dict | None = None) -> str:
    """SHA-256 over every array's name, dtype, shape and C-order bytes, by name (and
    first, if given, a NARX structure as canonical JSON)."""
    h = hashlib.sha256()
    if structure is not None:
        text = json.dumps(structure, sort_keys=True, separators=(",", ":"))
        h.update(b"narx_structure\n" + text.encode() + b"\n")
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        # The descriptor fixes the byte count that follows it: no ambiguity.
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode() + b"\n")
        h.update(a.tobytes())
    return h.hexdigest()


#: The dtypes a saved result holds (float16 is too coarse for models and gains;
#: integers and booleans would make integer initial states, inputs or gains).
_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def _check_arrays(arrays: dict, where: str) -> None:
    """A `ValueError` naming the first array that is not float32/float64 or not
    finite; `where` starts the message (the path, or what is saved)."""
    for name, a in arrays.items():
        if a.dtype not in _FLOATS:
            raise ValueError(
                f"{where}: array {name!r} is {a.dtype}; saved results hold float32 "
                "or float64 arrays only"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: array {name!r} holds NaN or inf values")


def _save(path, kind: str, arrays: dict, config, structure=None) -> None:
    if config is None:
        config = {}
    if not isinstance(config, dict):
        raise ValueError(f"config must be a dict or None, got {type(config).__name__}")
    try:
        json.dumps(config, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"config must be JSON-serialisable: {e}") from None
    arrays = {name: np.asarray(a) for name, a in arrays.items()}
    _check_arrays(arrays, f"cannot save {_WHAT[kind]} to {path}")
    meta = {
        "kind": kind,
        "config": config,
        "arrays": {
            name: {"dtype": a.dtype.str, "shape": list(a.shape)}
            for name, a in arrays.items()
        },
        **({} if structure is None else {"narx_structure": structure}),
        "sha256": _digest(arrays, structure),
    }
    save_npz(path, arrays, meta=meta)


def _parse_header(path, header: dict) -> SavedHeader:
    meta = header["meta"]
    if not isinstance(meta, dict) or "kind" not in meta:
        raise ValueError(
            f"{path}: not a saved jaxcmsd result (its header has no kind; was it "
            "written by save_npz?)"
        )
    try:
        kind, config, listed, sha = (
            meta[k] for k in ("kind", "config", "arrays", "sha256")
        )
        if kind not in KINDS:
            raise ValueError(f"kind {kind!r} is not one of {KINDS}")
        if not isinstance(config, dict) or not isinstance(sha, str):
            raise ValueError("config must be an object and sha256 a string")
        arrays = {
            name: (np.dtype(d["dtype"]).str, tuple(int(s) for s in d["shape"]))
            for name, d in listed.items()
        }
        structure = meta.get("narx_structure")
        if structure is not None:
            structure = _structure_fields(structure, kind)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"{path}: malformed header ({e})") from None
    return SavedHeader(kind, str(header["version"]), config, arrays, sha, structure)


_STRUCTURE_INTS = ("n_outputs", "n_inputs", "output_lags", "input_lags")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _structure_fields(structure, kind: str) -> dict:
    """The NARX structure of a header, checked to be exactly the six fields with
    JSON integers, a boolean and lists of integers (the values themselves are
    checked by `NARXStructure`)."""
    if kind != "model":
        raise ValueError(f"a saved {kind} has no narx_structure")
    want = set(_STRUCTURE_INTS) | {"current_input", "terms"}
    if not isinstance(structure, dict) or set(structure) != want:
        raise ValueError(f"narx_structure must be an object with fields {sorted(want)}")
    if not all(_is_int(structure[k]) for k in _STRUCTURE_INTS):
        raise ValueError(
            f"narx_structure: {', '.join(_STRUCTURE_INTS)} must be integers"
        )
    if not isinstance(structure["current_input"], bool):
        raise ValueError("narx_structure: current_input must be true or false")
    terms = structure["terms"]
    if not isinstance(terms, list) or not all(
        isinstance(t, list) and all(_is_int(v) for v in t) for t in terms
    ):
        raise ValueError("narx_structure: terms must be lists of integers")
    return structure


def _read(path, *, kind: str | None) -> tuple[dict, SavedHeader]:
    """Arrays and header of a saved result, checked against each other (and, for a
    given `kind`, against this version of jaxcmsd and that kind)."""
    arrays, raw = load_npz(path)
    if kind is not None and str(raw["version"]) != __version__:
        raise ValueError(
            f"{path}: written by jaxcmsd {raw['version']}, this is {__version__}; "
            "re-create it with this version"
        )
    header = _parse_header(path, raw)
    if kind is not None and header.kind != kind:
        raise ValueError(f"{path}: holds {_WHAT[header.kind]}, not {_WHAT[kind]}")
    held = {name: (a.dtype.str, a.shape) for name, a in arrays.items()}
    if set(held) != set(header.arrays):
        raise ValueError(
            f"{path}: the header lists arrays {sorted(header.arrays)} but the file "
            f"holds {sorted(held)}"
        )
    for name, (dtype, shape) in header.arrays.items():
        if held[name] != (dtype, shape):
            raise ValueError(
                f"{path}: array {name!r} is {held[name][0]} {held[name][1]}, the "
                f"header says {dtype} {shape}"
            )
    digest = _digest(arrays, header.narx_structure)
    if digest != header.sha256:
        raise ValueError(
            f"{path}: checksum mismatch (the arrays hash to {digest[:12]}..., the "
            f"header says {header.sha256[:12]}...): the file was modified or is "
            "corrupt"
        )
    return arrays, header


def _load(path, kind: str) -> tuple[dict, SavedHeader]:
    arrays, header = _read(path, kind=kind)
    _check_arrays(arrays, str(path))
    for name, a in arrays.items():
        # JAX in 32-bit mode would silently truncate float64 to float32.
        if jax.dtypes.canonicalize_dtype(a.dtype) != a.dtype:
            raise ValueError(
                f"{path}: array {name!r} is {a.dtype}, which JAX in 32-bit mode "
                "cannot hold; enable 64-bit mode first (in your script, or "
                "JAX_ENABLE_X64=1)"
            )
    return arrays, header


def _numbered(arrays: dict, prefix: str, start: int) -> list:
    """``arrays[prefix + str(i)]`` for ``i = start, start + 1, ...`` while present."""
    out, i = [], start
    while f"{prefix}{i}" in arrays:
        out.append(arrays[f"{prefix}{i}"])
        i += 1
    return out


def _check_names(path, arrays: dict, expected: set, what: str) -> None:
    if set(arrays) != expected:
        raise ValueError(
            f"{path}: a saved {what} holds arrays {sorted(expected)}, this file "
            f"holds {sorted(arrays)}"
        )


def read_header(path: str | os.PathLike[str]) -> SavedHeader:
    """Read and check the header of a saved result without building it.

    Any kind is accepted, and a file written by another jaxcmsd version is read too
    (its `version` says which): use it to find what a file holds and what produced
    it (`config`). The arrays are still checked against the header and its checksum.

    **Arguments:** `path`, a file written by `save_model`, `save_gains` or
    `save_dataset`.

    **Returns:** a `SavedHeader`.

    **Raises:** `ValueError` (the message starts with `path`) if the file is missing
    or unreadable, is not a saved result, has a malformed header, or its arrays do
    not match the header or the checksum.
    """
    return _read(path, kind=None)[1]


def save_model(
    path: str | os.PathLike[str],
    model: PolynomialModel | NARXModel,
    config: dict[str, Any] | None = None,
) -> None:
    """Save a polynomial model, eq. (1)-(3), or a NARX model, atomically.

    **Arguments:**

    - `path`: the file to write (conventionally `.npz`; folders are created).
    - `model`: a [`jaxcmsd.PolynomialModel`][], ``A_i`` `(n, n^i)`, ``B_i``
      `(n, m n^i)`, stored as arrays `A1 .. Ap`, `B0 .. Bq`; or a
      [`jaxcmsd.NARXModel`][], its coefficients stored as the array `theta`
      `(n_terms, n_outputs)` and its structure in the header (`narx_structure`,
      covered by the checksum).
    - `config`: a JSON-serialisable dict describing what produced the model.

    **Raises:** `ValueError` if `model` is neither, an array is not
    float32/float64 or holds NaN or inf (the message names it), or `config` is not
    JSON-serialisable; `OSError` if the file cannot be written.
    """
    if isinstance(model, NARXModel):
        s = model.structure
        structure = {
            "n_outputs": s.n_outputs,
            "n_inputs": s.n_inputs,
            "output_lags": s.output_lags,
            "input_lags": s.input_lags,
            "current_input": s.current_input,
            "terms": [list(t) for t in s.terms],
        }
        _save(path, "model", {"theta": model.theta}, config, structure)
        return
    if not isinstance(model, PolynomialModel):
        raise ValueError(
            "model must be a PolynomialModel or a NARXModel, got "
            f"{type(model).__name__}"
        )
    arrays = {f"A{i}": a for i, a in enumerate(model.A, start=1)}
    arrays |= {f"B{i}": b for i, b in enumerate(model.B)}
    _save(path, "model", arrays, config)


def load_model(path: str | os.PathLike[str]) -> PolynomialModel | NARXModel:
    """Load a model saved by `save_model` (bitwise, in its saved dtype).

    **Arguments:** `path`.

    **Returns:** the [`jaxcmsd.PolynomialModel`][], or the [`jaxcmsd.NARXModel`][]
    for a file whose header holds a NARX structure (`read_header(path)
    .narx_structure`). The header (`config`, `version`) is available from
    `read_header(path)`.

    **Raises:** `ValueError`, with a one-line message starting with `path`, if the
    file is missing or unreadable, has no or a malformed header, was written by
    another jaxcmsd version, is not a saved model, fails its checksum, holds an
    array that is not float32/float64 (int, bool, float16, complex, strings) or not
    finite (the message names the array and its dtype), holds inconsistent shapes
    or a NARX structure that is not valid, or holds float64 arrays while JAX is in
    32-bit mode, or would decompress to more than `jaxcmsd.io.max_file_bytes()`
    (checked before reading it).
    """
    arrays, header = _load(path, "model")
    if header.narx_structure is not None:
        _check_names(path, arrays, {"theta"}, "NARX model")
        fields = dict(header.narx_structure)
        try:
            fields["terms"] = [tuple(t) for t in fields["terms"]]
            return NARXModel(NARXStructure(**fields), arrays["theta"])
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    A = _numbered(arrays, "A", 1)
    B = _numbered(arrays, "B", 0)
    expected = {f"A{i}" for i in range(1, len(A) + 1)}
    expected |= {f"B{i}" for i in range(len(B))}
    _check_names(path, arrays, expected, "model")
    try:
        return PolynomialModel(A, B)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def _check_gains(gains) -> tuple:
    if not isinstance(gains, (tuple, list)) or not gains:
        raise ValueError(
            "gains must be a non-empty tuple (K_1, ..., K_r) of arrays, got "
            f"{type(gains).__name__}"
        )
    gains = tuple(np.asarray(k) for k in gains)
    if gains[0].ndim != 2:
        raise ValueError(f"K_1 must have shape (m, n), got {gains[0].shape}")
    m, n = gains[0].shape
    for j, k in enumerate(gains, start=1):
        if k.shape != (m, n**j):
            raise ValueError(f"K_{j} must have shape ({m}, {n**j}), got {k.shape}")
    return gains


def save_gains(
    path: str | os.PathLike[str],
    gains: Sequence[Real[ArrayLike, "m _"]],
    config: dict[str, Any] | None = None,
) -> None:
    """Save the gains ``(K_1, ..., K_r)`` of the feedback of eq. (12), atomically.

    **Arguments:**

    - `path`: the file to write.
    - `gains`: a tuple ``(K_1, ..., K_r)``, ``K_j`` of shape `(m, n^j)` (e.g.
      `PolynomialController.gains`), stored as arrays `K1 .. Kr`.
    - `config`: a JSON-serialisable dict describing what produced them.

    **Raises:** `ValueError` for gains of the wrong shapes, a gain that is not
    float32/float64 or holds NaN or inf (the message names it), or a `config` that is
    not JSON-serialisable; `OSError` if the file cannot be written.
    """
    gains = _check_gains(gains)
    _save(path, "gains", {f"K{j}": k for j, k in enumerate(gains, 1)}, config)


def load_gains(path: str | os.PathLike[str]) -> tuple[Float[Array, "m _"], ...]:
    """Load gains saved by `save_gains` (bitwise, in their saved dtype).

    **Arguments:** `path`.

    **Returns:** a tuple of JAX arrays ``(K_1, ..., K_r)``, ``K_j`` `(m, n^j)`, for
    [`jaxcmsd.PolynomialController`][].

    **Raises:** `ValueError` as `load_model`, for a file that is not saved gains.
    """
    arrays, _ = _load(path, "gains")
    gains = _numbered(arrays, "K", 1)
    _check_names(path, arrays, {f"K{j}" for j in range(1, len(gains) + 1)}, "gains")
    try:
        gains = _check_gains(gains)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return tuple(jnp.asarray(k) for k in gains)


_DATASET_ARRAYS = ("states", "inputs", "dt", "clean_states")


def save_dataset(
    path: str | os.PathLike[str], dataset: Dataset, config: dict[str, Any] | None = None
) -> None:
    """Save an experiment's dataset, atomically.

    **Arguments:**

    - `path`: the file to write.
    - `dataset`: a [`jaxcmsd.Dataset`][]: `states` `(N+1, n)`, `inputs` `(N, m)`,
      `dt` and `clean_states` `(N+1, n)`, stored under those names.
    - `config`: a JSON-serialisable dict describing the experiment.

    **Raises:** `ValueError` if `dataset` is not a `Dataset`, an array is not
    float32/float64 or holds NaN or inf (the message names it), or `config` is not
    JSON-serialisable; `OSError` if the file cannot be written.
    """
    if not isinstance(dataset, Dataset):
        raise ValueError(f"dataset must be a Dataset, got {type(dataset).__name__}")
    _save(path, "dataset", {k: getattr(dataset, k) for k in _DATASET_ARRAYS}, config)


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Load a dataset saved by `save_dataset` (bitwise, in its saved dtype).

    **Arguments:** `path`.

    **Returns:** the [`jaxcmsd.Dataset`][].

    **Raises:** `ValueError` as `load_model`, for a file that is not a saved dataset.
    """
    arrays, _ = _load(path, "dataset")
    _check_names(path, arrays, set(_DATASET_ARRAYS), "dataset")
    if arrays["dt"].shape != ():
        raise ValueError(f"{path}: dt must be a scalar, got {arrays['dt'].shape}")
    try:
        return Dataset(*(arrays[k] for k in _DATASET_ARRAYS))
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
