"""Reading input-output records from files made elsewhere: a plain CSV with a header
row, a plain NumPy `.npz`, or a dataset saved by `jaxcmsd.save_dataset`, with the
columns chosen by name.

The reading is strict, as the command line's is (docs/ERRORS.md): every chosen cell
is a decimal number (``1.5``, ``-2e-3``; not ``1_0``, ``inf``, ``nan`` or an empty
cell), every row has the header's number of cells, and anything else is a
`ValueError` whose message starts with the path and names the line and the column.
Files are read within the size ceiling of `jaxcmsd.io.max_file_bytes` (1 GiB unless
``JAXCMSD_MAX_FILE_BYTES`` says otherwise), an `.npz` without pickle.
"""

import csv
import os
import re
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._custom_types import ScalarLike
from ._data import IODataset
from ._saved import load_dataset
from .io import (
    DECIMAL,
    DIGITS,
    FORMAT_KEY,
    MAX_FILE_BYTES_ENV,
    check_readable,
    excerpt,
    max_file_bytes,
    read_npz,
)

# A whole column of decimals (`jaxcmsd.io.DECIMAL`), one per line, white space around
# each: one pass over the column too (possessive, and each line's parts unambiguous).
_COLUMN = re.compile(
    rf"(?:[ \t]*+{DECIMAL.pattern}[ \t]*+\n)*+[ \t]*+{DECIMAL.pattern}[ \t]*+",
    re.ASCII,
)

# The characters a column of decimals may hold: a cell with any other is refused by
# one C-speed `str.translate` before any pattern runs on it.
_NOT_NUMERIC = str.maketrans("", "", "0123456789+-.eE \t\n")


def _is_decimal(cell: str) -> bool:
    return not cell.translate(_NOT_NUMERIC) and DECIMAL.fullmatch(cell) is not None


#: The most column names a message lists.
_NAMES_SHOWN = 20


def _names(names, quoted: bool = True) -> str:
    """The column names for a message: at most `_NAMES_SHOWN` of them, each shortened
    (a header may hold a million names, or one of megabytes), quoted or not."""
    shown = ", ".join(excerpt(n, quoted=quoted) for n in list(names)[:_NAMES_SHOWN])
    if len(names) > _NAMES_SHOWN:
        shown += f", ... ({len(names):,} in all)"
    return shown


def _specs(value, what: str) -> tuple:
    """Column choices: one name or index, or a non-empty sequence of them."""
    if isinstance(value, (str, int)) and not isinstance(value, bool):
        return (value,)
    try:
        specs = tuple(value)
    except TypeError:
        raise ValueError(
            f"{what} must be column names or 0-based indices, got {excerpt(value)}"
        ) from None
    if not specs or not all(
        isinstance(s, (str, int)) and not isinstance(s, bool) for s in specs
    ):
        raise ValueError(
            f"{what} must be a non-empty sequence of column names or 0-based "
            f"indices, got {excerpt(value)}"
        )
    return specs


def _is_npz(path: Path) -> bool:
    suffix = path.suffix.lower()
    if suffix in (".npz", ".csv"):
        return suffix == ".npz"
    return zipfile.is_zipfile(path)


def load_io_data(
    path: str | os.PathLike[str],
    *,
    inputs: str | int | Sequence[str | int],
    outputs: str | int | Sequence[str | int],
    dt: ScalarLike | None = None,
    max_samples: int | None = None,
) -> IODataset:
    """Load an input-output record from a file, choosing its columns.

    **Files:**

    - **CSV** (`.csv`, or any file that is not a zip archive): UTF-8 text whose first
      line (after blank lines and lines starting with ``#``, which are skipped
      anywhere, and an optional byte-order mark) is a header of column names,
      quoted or not; then one row of numbers per sample. An empty last column (a
      trailing comma on every line, as in the Silverbox benchmark's file) is
      ignored. A first line of numbers is refused (a header is required, so that no
      data row is ever taken for one).
    - **NPZ** (`.npz`, or a zip archive): a plain NumPy archive (no pickle); a column
      is an array by its key, 1-D of length N (or `(N, 1)`), or one column of a 2-D
      array, ``"KEY:J"`` (0-based). Arrays of any float or integer dtype; float32
      stays float32.
    - **A saved dataset** (`jaxcmsd.save_dataset`, checksum verified): as an NPZ
      with the arrays ``states`` (its first N states, measured with ``inputs[k]``),
      ``inputs`` and ``dt``: e.g. ``outputs=("states:0",), inputs=("inputs:0",)``.

    **Arguments:**

    - `path`: the file.
    - `inputs`, `outputs`: the columns of ``u`` and ``y``: names (a CSV's header
      names, an NPZ's keys), or for a CSV also 0-based column indices (ints, or
      strings of digits that are not a header name); one name, or a sequence of
      them.
    - `dt`: the sample time (s). Default: the file's, a ``dt`` key of an NPZ (a
      scalar) or a ``dt`` column of a CSV (constant); an error if it has none.
    - `max_samples`: if given, a file of more samples is refused before its numbers
      are parsed (the command line's load limit).

    **Returns:** an `jaxcmsd.IODataset`, `outputs` `(N, len(outputs))`, `inputs`
    `(N, len(inputs))`.

    **Raises:** `ValueError`, with a message starting with `path`, for a missing,
    unreadable or too large file, a missing column (naming it and the available
    ones), a malformed cell or row (naming the line and the column), non-finite or
    non-numeric arrays, columns of different lengths, more than `max_samples`
    samples, or no sample time.
    """
    inputs = _specs(inputs, "inputs")
    outputs = _specs(outputs, "outputs")
    path = check_readable(path)
    roles = ("output",) * len(outputs) + ("input",) * len(inputs)
    read = _npz_columns if _is_npz(path) else _csv_columns
    columns, file_dt = read(path, outputs + inputs, roles, max_samples)
    lengths = {c.shape[0] for c in columns}
    if len(lengths) != 1:
        shown = ", ".join(
            f"{s!s}: {c.shape[0]}" for s, c in zip(outputs + inputs, columns)
        )
        raise ValueError(f"{path}: the columns have different lengths ({shown})")
    if dt is None:
        dt = file_dt
    if dt is None:
        raise ValueError(
            f"{path}: no sample time: the file has no 'dt' "
            f"{'key' if _is_npz(path) else 'column'} and no dt was given"
        )
    dtype = np.result_type(*columns)
    y = np.stack(columns[: len(outputs)], axis=1).astype(dtype, copy=False)
    u = np.stack(columns[len(outputs) :], axis=1).astype(dtype, copy=False)
    try:
        return IODataset(y, u, dt)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


# --- CSV -----------------------------------------------------------------------------


def _check_size(path: Path) -> None:
    limit = max_file_bytes()
    size = path.stat().st_size
    if size > limit:
        raise ValueError(
            f"{path}: {size} bytes, more than the limit of {limit} bytes (raise it "
            f"with {MAX_FILE_BYTES_ENV})"
        )


def _csv_lines(path: Path) -> tuple[list[int], list[str]]:
    """The line numbers and texts of the lines that are neither blank nor comments."""
    _check_size(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text (CSV) file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise ValueError(f"{path} line {line}: holds a NUL byte (not a text file)")
    text = text.removeprefix("\ufeff")
    raw = text.split("\n")
    if "\r" in text:
        raw = [line.removesuffix("\r") for line in raw]
    kept = [
        (number, line)
        for number, line in enumerate(raw, start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    numbers = [number for number, _ in kept]
    lines = [line for _, line in kept]
    return numbers, lines


def _split(path: Path, numbers: list[int], lines: list[str]) -> list[list[str]]:
    """The cells of each line (`csv` quoting only where a line has a quote)."""
    if not any('"' in line for line in lines):
        return [line.split(",") for line in lines]
    rows = []
    for number, line in zip(numbers, lines):
        try:
            rows.append(next(csv.reader([line], strict=True)))
        except csv.Error as e:
            raise ValueError(f"{path} line {number}: not a CSV line ({e})") from None
    return rows


def _cells(path: Path, numbers: list[int], lines: list[str], names: list[str]):
    """`column(j)`: the cells of column `j`, every row checked to hold the header's
    cells (and perhaps an empty last one, a trailing comma)."""
    width = len(names)
    if not any('"' in line for line in lines):
        # The fast path (one split of the whole text, no list per line) where every
        # line has the same number of commas.
        counts = {line.count(",") for line in lines}
        if len(counts) == 1 and (stride := counts.pop() + 1) in (width, width + 1):
            flat = ",".join(lines).split(",")
            if stride == width or not any(c.strip() for c in flat[width::stride]):
                return lambda j: flat[j::stride]
    rows = _split(path, numbers, lines)
    for number, row in zip(numbers, rows):
        if len(row) == width + 1 and not row[-1].strip():
            continue  # a trailing comma
        if len(row) != width:
            raise ValueError(
                f"{path} line {number}: expected {width} cells "
                f"({_names(names, quoted=False)}), got {len(row)}"
            )
    return lambda j: [row[j] for row in rows]


def _chosen_once(path: Path, specs, chosen, roles) -> None:
    """Refuse a column chosen twice (by name and by index, say): an output that is
    also an input would make a model of the identity, fitting perfectly."""
    first = {}
    for spec, which, role in zip(specs, chosen, roles):
        if which in first:
            spec0, role0 = first[which]
            how = f"as an {role0} and as an {role}" if role0 != role else "twice"
            alias = (
                "" if spec0 == spec else f" (as {excerpt(spec0)} and {excerpt(spec)})"
            )
            raise ValueError(
                f"{path}: column {excerpt(spec0)} is chosen {how}{alias}; choose each "
                "column once"
            )
        first[which] = (spec, role)


def _column_index(spec, names: list[str], path: Path) -> int:
    available = _names(names)
    if isinstance(spec, int):
        if not 0 <= spec < len(names):
            raise ValueError(
                f"{path}: no column {spec}: it has {len(names)} columns "
                f"(0..{len(names) - 1}: {available})"
            )
        return spec
    if names.count(spec) > 1:
        raise ValueError(
            f"{path}: the header names column {excerpt(spec)} more than once"
        )
    if spec in names:
        return names.index(spec)
    if DIGITS.fullmatch(spec):
        return _column_index(int(spec), names, path)
    raise ValueError(f"{path}: no column {excerpt(spec)}; its columns are {available}")


def _parse_column(path, cells, name, numbers) -> np.ndarray:
    # One match over the whole column is the fast path; cell by cell finds the bad
    # one (and is the rule: a cell is a decimal once stripped of white space).
    text = "\n".join(cells)
    if text.translate(_NOT_NUMERIC) or not _COLUMN.fullmatch(text):
        bad = next((i for i, c in enumerate(cells) if not _is_decimal(c.strip())), None)
        if bad is not None:
            raise ValueError(
                f"{path} line {numbers[bad]}, column {excerpt(name)}: expected a "
                f"decimal number, got {excerpt(cells[bad].strip())}"
            )
        cells = [c.strip() for c in cells]
    values = np.array(cells, dtype=np.float64)
    if not np.all(np.isfinite(values)):  # e.g. 1e999
        bad = int(np.argmin(np.isfinite(values)))
        raise ValueError(
            f"{path} line {numbers[bad]}, column {excerpt(name)}: "
            f"{excerpt(cells[bad])} is not a finite float64"
        )
    return values


def _csv_columns(path: Path, specs, roles, max_samples):
    numbers, lines = _csv_lines(path)
    if not lines:
        raise ValueError(f"{path}: empty (no header line of column names)")
    header_number, *numbers = numbers
    header, *lines = lines
    names = [n.strip() for n in _split(path, [header_number], [header])[0]]
    if len(names) > 1 and names[-1] == "":
        names = names[:-1]  # a trailing comma
    if all(DECIMAL.fullmatch(n) for n in names):
        raise ValueError(
            f"{path} line {header_number}: expected a header of column names, got "
            f"numbers {excerpt(header)}; add a first line naming the columns (e.g. "
            "'u,y')"
        )
    if "" in names:
        raise ValueError(
            f"{path} line {header_number}: column {names.index('')} of the header "
            "has no name"
        )
    if max_samples is not None and len(lines) > max_samples:
        raise ValueError(
            f"{path}: {len(lines):,} samples, more than max_samples = {max_samples:,}"
        )
    if not lines:
        raise ValueError(f"{path}: no data rows after the header")
    chosen = [_column_index(s, names, path) for s in specs]
    _chosen_once(path, specs, chosen, roles)
    column = _cells(path, numbers, lines, names)
    columns = [_parse_column(path, column(j), names[j], numbers) for j in chosen]
    dt = None
    if "dt" in names:
        values = _parse_column(path, column(names.index("dt")), "dt", numbers)
        if np.any(values != values[0]):
            raise ValueError(f"{path}: the 'dt' column is not constant")
        dt = float(values[0])
    return columns, dt


# --- NPZ -----------------------------------------------------------------------------


def _npz_arrays(path: Path) -> dict:
    arrays = read_npz(path)
    if FORMAT_KEY not in arrays:
        return arrays
    # A saved result: only a dataset holds records, and its checksum is checked.
    data = load_dataset(path)
    n = data.n_samples
    return {
        "states": np.asarray(data.states)[:n],
        "inputs": np.asarray(data.inputs),
        "dt": np.asarray(data.dt),
    }


def _describe(arrays: dict) -> str:
    items = sorted(arrays.items())
    shown = ", ".join(f"{excerpt(k)} {a.shape}" for k, a in items[:_NAMES_SHOWN])
    if len(items) > _NAMES_SHOWN:
        shown += f", ... ({len(items):,} arrays in all)"
    return shown


def _npz_column(path: Path, arrays: dict, spec) -> tuple[np.ndarray, tuple]:
    """The column `spec` of an archive, and which it is: ``(key, j)`` (``j`` None for
    a 1-D array)."""
    if not isinstance(spec, str):
        raise ValueError(
            f"{path}: the columns of an .npz file are chosen by key ('KEY' or "
            f"'KEY:J'), got {excerpt(spec)}; it holds {_describe(arrays)}"
        )
    key, column = spec, None
    if spec not in arrays and ":" in spec:
        head, _, tail = spec.rpartition(":")
        if head in arrays and DIGITS.fullmatch(tail):
            key, column = head, int(tail)
    if key not in arrays:
        raise ValueError(
            f"{path}: no array {excerpt(spec)}; it holds {_describe(arrays)}"
        )
    a = arrays[key]
    if a.dtype.kind not in "fiu":
        raise ValueError(
            f"{path}: array {excerpt(key)} is {a.dtype}; a column holds real numbers "
            "(float or integer)"
        )
    if column is None:
        if a.ndim == 2 and a.shape[1] == 1:
            a, column = a[:, 0], 0
        elif a.ndim != 1:
            raise ValueError(
                f"{path}: array {excerpt(key)} has shape {a.shape}; a column is 1-D, "
                f"or one column of a 2-D array, e.g. {excerpt(key + ':0')}"
            )
    else:
        if a.ndim != 2 or not column < a.shape[1]:
            raise ValueError(
                f"{path}: {excerpt(spec)}: array {excerpt(key)} has shape {a.shape}, "
                f"no column {column}"
            )
        a = a[:, column]
    if a.dtype.kind != "f":
        a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.argmin(np.isfinite(a)))
        raise ValueError(
            f"{path}: {excerpt(spec)} is not finite (sample {bad}: {a[bad]})"
        )
    return a, (key, column)


def _npz_columns(path: Path, specs, roles, max_samples):
    arrays = _npz_arrays(path)
    columns, chosen = zip(*(_npz_column(path, arrays, s) for s in specs))
    _chosen_once(path, specs, chosen, roles)
    n = columns[0].shape[0]
    if max_samples is not None and n > max_samples:
        raise ValueError(
            f"{path}: {n:,} samples, more than max_samples = {max_samples:,}"
        )
    dt = None
    if "dt" in arrays:
        value = arrays["dt"]
        if value.size != 1 or value.dtype.kind not in "fiu":
            raise ValueError(
                f"{path}: array 'dt' must be one number, got {value.dtype} "
                f"{value.shape}"
            )
        dt = float(value.reshape(()))
    return columns, dt
