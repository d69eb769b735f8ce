"""Checking the command line's arguments: numbers, files, the true plant
(``--system``, ``--param``, ``--convention``), the grid coordinates (``--coords``),
the integrator (``--integrator``) and the load limits.

Every mistake raises `UserError`, which `jaxcmsd.cli.main` turns into one line on
stderr and exit code 2; the checks come before any computation, so a mistake costs no
compile time. Only the public API of jaxcmsd is used here.
"""

import contextlib
import dataclasses
import os
import re
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc
from jaxcmsd.io import DECIMAL, check_writable, excerpt
from jaxcmsd.systems import CMSDParams, Duffing, MassSpringChain, Pendulum


class UserError(Exception):
    """A mistake in the command line or its inputs: one line, non-zero exit."""


# --- Load limits ---------------------------------------------------------------------
# The largest sizes the command line accepts, checked from the arguments (and the
# shapes in a file's header) before anything is allocated, so that a typo cannot
# exhaust the machine's memory. The library has no fixed limits (it refuses only an
# array larger than the device's memory): past them, call it from Python
# (`jaxcmsd.sweep` runs large batches in chunks).

#: The most samples N of ``simulate`` (``--samples``, or the rows of ``--inputs``).
MAX_SAMPLES = 1_000_000
#: ``--system chain:N``: states n = 2N.
MAX_STATES = 1_000
#: The most steps of a closed loop of ``sweep`` and ``tune`` (``--steps``).
MAX_STEPS = 1_000_000
#: The most runs of ``sweep`` (``--grid N``: N * N runs, or ``--random N``) and of
#: ``tune`` (``--train`` + ``--test``).
MAX_RUNS = 100_000
#: Numbers one command computes at once: ``simulate`` (N + 1) n states; ``sweep``
#: runs x steps; ``tune`` (train + test) x (steps + 1) x n.
MAX_VALUES = 100_000_000
#: ``design``/``tune --degree``: the entries of the gains K_1..K_r, sum_j m n^j (the
#: CMSD: r <= 10); ``identify --structure unique:D:I``: the entries of A_1..A_D,
#: B_0..B_I; ``identify --structure narx:NA:NB:DEGREE``: its table of terms, terms x
#: DEGREE variable indices.
MAX_ENTRIES = 10_000_000
#: ``identify --structure narx:NA:NB:DEGREE``: the structure's terms, every monomial
#: of degree <= DEGREE in its v lagged variables, C(v + DEGREE, DEGREE) (narx:4:4:3:
#: 220); its regressor, samples x terms, is held to `MAX_VALUES`.
MAX_TERMS = 10_000
#: ``tune --iterations``, ``reproduce --tuning-iterations``: optimizer steps (each is
#: a whole batch of closed loops, and the history keeps every one).
MAX_ITERATIONS = 100_000
#: ``reproduce --tuning-seeds``: tuning runs per objective.
MAX_SEEDS = 1_000
#: Seeds of ``jax.random.key``: ``0 <= SEED < 2**32``.
MAX_SEED = 2**32

#: What the messages say to go past a limit.
BEYOND = (
    "for more, call the library from Python (jaxcmsd.sweep runs large batches in "
    "chunks)"
)

#: The load limits in one line, as ``--help`` prints them.
LIMITS_HELP = (
    f"load limits: samples <= {MAX_SAMPLES:,}, states <= {MAX_STATES:,}, steps <= "
    f"{MAX_STEPS:,}, runs <= {MAX_RUNS:,}, iterations <= {MAX_ITERATIONS:,}, "
    f"runs x steps and samples x states <= "
    f"{MAX_VALUES:,}, entries of the gains or model arrays <= {MAX_ENTRIES:,}, "
    f"NARX terms <= {MAX_TERMS:,}, "
    "0 <= seed < 2**32; input files <= 1 GiB uncompressed (JAXCMSD_MAX_FILE_BYTES)"
)


def limit(value: int, maximum: int, what: str) -> int:
    """A user error naming `what` (e.g. ``"--grid 400: 160000 runs"``) if `value`
    exceeds the load limit `maximum`."""
    if value > maximum:
        raise UserError(
            f"{what}: more than the command line's limit of {maximum:,}; {BEYOND}"
        )
    return value


def entries(n: int, m: int, degree: int, start: int = 1) -> int:
    """``sum_{j=start..degree} m n^j``, stopping once past `MAX_ENTRIES`."""
    total = 0
    for j in range(start, degree + 1):
        total += m * n**j
        if total > MAX_ENTRIES:
            break
    return total


def seed(value: int, flag: str = "--seed") -> int:
    if not 0 <= value < MAX_SEED:
        raise UserError(f"{flag} {value}: must be in [0, 2**32)")
    return value


def limit_steps(steps: int) -> int:
    """``--steps`` of ``sweep`` and ``tune``: at least 1, at most `MAX_STEPS`."""
    steps = at_least(steps, 1, "--steps")
    return limit(steps, MAX_STEPS, f"--steps {steps}")


def limit_degree(degree: int, n: int, m: int) -> None:
    """``--degree`` of ``design`` and ``tune``: the entries of the gains K_1..K_r of
    `m` inputs and `n` states held to `MAX_ENTRIES`."""
    size = entries(n, m, degree)
    limit(size, MAX_ENTRIES, f"--degree {degree}: gains of {size:,}+ entries")


# --- Numbers and files -------------------------------------------------------------

# Python's float() and int() also take "1_0", "inf", "nan", " 1 " and "١٢"; these
# do not (`jaxcmsd.io.DECIMAL`, the rule of the CSV readers too).
_INTEGER = re.compile(r"[+-]?\d+", re.ASCII)


def decimal(text: str) -> float:
    """A finite decimal number (``"1.5"``, ``"-2e-3"``); `ValueError` otherwise."""
    try:
        value = float(text)
        finite = bool(np.isfinite(value))
    except (TypeError, ValueError):
        finite = True
    if finite and isinstance(text, str) and DECIMAL.fullmatch(text):
        return value
    raise ValueError(
        f"not a {'decimal' if finite else 'finite'} number: {excerpt(text)}"
    )


def integer(text: str) -> int:
    """An integer in decimal digits (``"12"``, ``"-3"``); `ValueError` otherwise."""
    if not isinstance(text, str) or not _INTEGER.fullmatch(text):
        raise ValueError(f"not an integer: {excerpt(text)}")
    if len(text.lstrip("+-").lstrip("0")) > 4000:
        # Past any limit of the command line (and int() refuses over 4300 digits).
        raise ValueError(f"not an integer of a usable size: {excerpt(text)}")
    return int(text)


#: The longest message line the command line prints: a longer one (a value of
#: megabytes, a header of a million names) keeps its start and its end.
MESSAGE_CHARS = 1000
#: The longest run of characters without a space that a message shows whole.
WORD_CHARS = 130
_LONG_WORD = re.compile(rf"\S{{{WORD_CHARS + 1},}}")


def brief(message: str) -> str:
    """`message` for one line on stderr: every run of more than `WORD_CHARS`
    characters without a space shortened to its start and end
    (`jaxcmsd.io.excerpt`), and the whole kept to about `MESSAGE_CHARS` characters."""
    message = _LONG_WORD.sub(
        lambda m: excerpt(m.group(), WORD_CHARS, quoted=False), message
    )
    if len(message) > MESSAGE_CHARS:
        omitted = len(message) - 800
        message = f"{message[:600]} …({omitted:,} characters)… {message[-200:]}"
    return message


# argparse names the type in its message: "invalid float value: '1_0'".
decimal.__name__, integer.__name__ = "float", "int"


def _decimals(
    text: str, what: str, expected: str, finite: str = "the numbers must be finite"
) -> np.ndarray:
    """Comma-separated finite decimals; a `UserError` "`what`: ..." otherwise."""
    try:
        return np.array([decimal(v.strip()) for v in text.split(",")], np.float64)
    except ValueError as e:
        if "finite" in str(e):
            raise UserError(f"{what}: {finite}") from None
        raise UserError(f"{what}: expected {expected}") from None


def floats(text: str, flag: str, size: int | None = None) -> np.ndarray:
    """A comma-separated list of finite numbers, e.g. ``"0.7,0,0.1,0"``."""
    values = _decimals(text, f"{flag} {text}", "comma-separated numbers, e.g. 1,0.5")
    if size is not None and values.size != size:
        raise UserError(f"{flag} {text}: expected {size} numbers, got {values.size}")
    return values


def positive(value, flag: str):
    if not np.isfinite(value) or value <= 0:
        raise UserError(f"{flag} {value}: must be a finite number > 0")
    return value


def at_least(value: int, low: int, flag: str) -> int:
    if value < low:
        raise UserError(f"{flag} {value}: must be >= {low}")
    return value


def u_max(value):
    if value is not None and (not np.isfinite(value) or value < 0):
        raise UserError(f"--u-max {value}: must be a finite number >= 0")
    return value


def out_path(path, flag: str = "--out") -> Path:
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path}: is a folder; give a file name")
    return path


def same_file(a: Path, b: Path) -> bool:
    """Whether `a` and `b` are one file or folder: the same path, resolved, or (where
    both exist) `os.path.samefile` (symlinks, hard links, bind mounts)."""
    if os.path.abspath(a) == os.path.abspath(b):
        return True
    # A symlink loop raises (RuntimeError on Python 3.11): then try samefile.
    with contextlib.suppress(OSError, RuntimeError):
        if a.resolve() == b.resolve():
            return True
    try:
        return os.path.samefile(a, b)  # hard links, bind mounts
    except OSError:
        return False  # one of them does not exist (yet)


def paths(inputs: dict, outputs: dict) -> dict:
    """Check a command's files before any work: every output (flag -> path, or None)
    is not a folder, is none of the inputs (flag -> path; compared as resolved paths
    and, where both exist, `os.path.samefile`: symlinks and hard links too), is not
    another output, and can be written (`jaxcmsd.io.check_writable`). Returns the
    outputs as `Path`s (flag -> Path or None)."""
    checked = {}
    for flag, path in outputs.items():
        if path is None:
            checked[flag] = None
            continue
        path = out_path(path, flag)
        for in_flag, source in inputs.items():
            if source is not None and same_file(path, Path(source)):
                raise UserError(
                    f"{flag} {path}: is the input {in_flag} {source}; give another "
                    "file name (an input is never overwritten)"
                )
        for other_flag, other in checked.items():
            if other is not None and same_file(path, other):
                raise UserError(
                    f"{flag} {path}: is also {other_flag}; give each output its own "
                    "file name"
                )
        try:
            check_writable(path)
        except OSError as e:
            raise UserError(
                f"{flag} {path}: cannot write ({e.strerror or e})"
            ) from None
        checked[flag] = path
    return checked


# --- Ctrl-C --------------------------------------------------------------------------

_interrupted = threading.Event()


@contextlib.contextmanager
def ctrl_c():
    """Within the block, Ctrl-C (SIGINT) raises `KeyboardInterrupt` as usual and is
    also remembered: Python drops an exception raised where it cannot propagate
    (e.g. in a garbage-collector callback of JAX), so `save` checks (`interrupted`)
    before writing anything, and an interrupted command leaves no output."""
    _interrupted.clear()
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        _interrupted.set()
        raise KeyboardInterrupt

    def unraisable(info):  # the dropped KeyboardInterrupt: remembered, not printed
        if not isinstance(info.exc_value, KeyboardInterrupt):
            hook(info)

    hook = sys.unraisablehook
    previous = signal.signal(signal.SIGINT, handler)
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = hook


@contextlib.contextmanager
def one_line_warnings(prog: str) -> Iterator[None]:
    """Within the block, every warning is one line on stderr, ``PROG: warning: ...``,
    as the command line's errors are (Python's own format adds a second line, the
    source line that warned, which means nothing to a user of the command)."""

    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).removeprefix("jaxcmsd: ")  # the library's own prefix
        print(f"{prog}: warning: {brief(text)}", file=file or sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def interrupted() -> None:
    """Raise `KeyboardInterrupt` if Ctrl-C was pressed (see `ctrl_c`)."""
    if _interrupted.is_set():
        raise KeyboardInterrupt


def load(loader, path, flag: str):
    """`loader(path)` with its errors (missing, foreign, tampered, wrong kind, other
    version, malformed, too large) as one-line user errors naming the option."""
    try:
        return loader(path)
    except (OSError, ValueError) as e:
        raise UserError(f"{flag} {e}") from None


def save(saver, path, flag: str, *args, **kwargs) -> None:
    interrupted()
    try:
        saver(path, *args, **kwargs)
    except OSError as e:
        raise UserError(f"{flag} {path}: cannot write ({e.strerror or e})") from None
    except ValueError as e:  # e.g. a NaN the savers refuse
        raise UserError(f"{flag} {e}") from None


# --- The true plant: --system, --convention, --param --------------------------------

#: The systems ``--system`` accepts, as the help and the messages list them: the
#: paper's CMSD (the default), `jaxcmsd.systems.Duffing`, `jaxcmsd.systems.Pendulum`
#: and a `jaxcmsd.systems.MassSpringChain` of N masses.
SYSTEMS = "cmsd, duffing, pendulum or chain:N"


@dataclasses.dataclass(frozen=True)
class Plant:
    """The true plant of a command: the system (parameters applied), its
    ``--system`` spec, a label for messages and the ``--param`` values given."""

    system: jc.AbstractSystem
    spec: str
    overrides: dict

    @property
    def is_cmsd(self) -> bool:
        return self.spec == "cmsd"

    @property
    def label(self) -> str:
        """How messages name the plant, e.g. ``"the CMSD plant"``."""
        return "the CMSD plant" if self.is_cmsd else f"the {self.spec} plant"

    @property
    def n(self) -> int:
        return self.system.n_states

    @property
    def m(self) -> int:
        return self.system.n_inputs

    def require(self, n: int, m: int, flag: str, path) -> None:
        """A user error unless a loaded model or gains fit the plant's (n, m)."""
        if (n, m) != (self.n, self.m):
            raise UserError(
                f"{flag} {path}: has n={n} states and m={m} inputs; {self.label} has "
                f"n={self.n} and m={self.m} (choose the plant with --system)"
            )

    def params_json(self) -> dict:
        """The floating parameters, as numbers (scalars) or lists (arrays)."""
        return params_json(self.system)


def parse_system(spec: str) -> jc.AbstractSystem:
    """The system named by a ``--system`` spec, with its default parameters."""
    if spec == "cmsd":
        return CMSDParams()
    if spec == "duffing":
        return Duffing()
    if spec == "pendulum":
        return Pendulum()
    head, _, tail = spec.partition(":")
    if head == "chain":
        try:
            n_masses = integer(tail.strip())
        except ValueError:
            n_masses = 0
        if n_masses < 1:
            raise UserError(
                f"--system {spec}: expected chain:N with N >= 1 masses, e.g. chain:3"
            )
        limit(2 * n_masses, MAX_STATES, f"--system {spec}: {2 * n_masses} states")
        return MassSpringChain(n_masses)
    raise UserError(f"--system {spec}: expected {SYSTEMS}")


def _floating_fields(system) -> list[str]:
    names = []
    for field in dataclasses.fields(system):
        value = getattr(system, field.name)
        if isinstance(value, float) or eqx.is_inexact_array(value):
            names.append(field.name)
    return names


def params_json(system) -> dict:
    out = {}
    for name in _floating_fields(system):
        value = np.asarray(getattr(system, name), np.float64)
        out[name] = float(value) if value.ndim == 0 else value.tolist()
    return out


def _param_value(system, name: str, text: str, item: str):
    """The new value of parameter `name`: a number, or for an array parameter one
    number (broadcast) or one per element."""
    try:
        current = jc.get_param(system, name)
    except ValueError as e:
        known = ", ".join(_floating_fields(system))
        raise UserError(f"--param {item}: {e} (its parameters: {known})") from None
    if isinstance(current, bool) or not (
        isinstance(current, float) or eqx.is_inexact_array(current)
    ):
        known = ", ".join(_floating_fields(system))
        raise UserError(
            f"--param {item}: {name!r} is not a floating parameter of "
            f"{type(system).__name__} (its parameters: {known})"
        )
    shape = np.shape(current)
    size = int(np.prod(shape))
    values = _decimals(
        text,
        f"--param {item}",
        "a number (or comma-separated numbers for an array parameter)",
        finite="the value must be finite",
    )
    if values.size not in {1, size}:
        raise UserError(
            f"--param {item}: {name!r} has {size} elements; give 1 or {size} numbers"
        )
    if not shape:
        return float(values[0])
    return jnp.asarray(
        np.broadcast_to(values, shape).copy(), jnp.asarray(current).dtype
    )


def _eager_check(system) -> None:
    """The system's own run-time checks (e.g. positive masses), run now, eagerly, so
    that a bad parameter is a user error rather than a failure inside a compiled run."""
    try:
        jax.block_until_ready(jax.tree.map(jnp.asarray, system).check())
    except Exception as e:  # equinox.EquinoxRuntimeError: find its own message
        lines = [ln for ln in str(e).splitlines() if "EquinoxRuntimeError: " in ln]
        message = lines[-1].split("EquinoxRuntimeError: ", 1)[1] if lines else str(e)
        raise UserError(f"--param: {message.strip()}") from None


def plant(args) -> Plant:
    """The true plant of `args.system`, `args.convention` (cmsd only) and
    `args.param` (``NAME=VALUE`` items, applied by `jaxcmsd.replace_params` after the
    convention)."""
    spec = args.system.strip().lower()
    system = parse_system(spec)
    if isinstance(system, MassSpringChain):
        spec = f"chain:{system.n_masses}"  # e.g. "chain: 3" -> "chain:3"
    if spec == "cmsd":
        system = CMSDParams.paper(args.convention or "printed")
    elif args.convention is not None:
        raise UserError(
            f"--convention: only with --system cmsd (the mass convention of the "
            f"paper's plant), not {spec}"
        )
    overrides = {}
    for item in args.param or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name or not text.strip():
            raise UserError(f"--param {item}: expected NAME=VALUE, e.g. k1=0.5")
        value = _param_value(system, name, text.strip(), item)
        system = jc.replace_params(system, {name: value})
        overrides[name] = np.asarray(value, np.float64).tolist()
    if overrides:
        _eager_check(system)
    return Plant(system, spec, overrides)


def plant_config(args, plant: Plant) -> dict:
    """What the header records of the true plant (``sweep``, ``tune``)."""
    return {
        "system": plant.spec,
        **({"convention": args.convention or "printed"} if plant.is_cmsd else {}),
        "params": plant.params_json(),
        "param_overrides": plant.overrides,
    }


def state_names(system) -> tuple[str, ...]:
    """The system's state names in ASCII, for terminals and files (the CMSD's
    ``Ω1`` is ``Omega1``)."""
    return tuple(name.replace("Ω", "Omega") for name in system.state_names)


# --- --coords and --integrator ------------------------------------------------------


def default_coords(p: Plant) -> tuple[int, int]:
    """The CMSD's displacements ``(x1, x2)``; the first two states otherwise."""
    return (0, 2) if p.is_cmsd else (0, 1)


def coords(text: str | None, p: Plant) -> tuple[int, int]:
    """The two state indices of ``--coords I,J`` (distinct, in ``[0, n)``)."""
    if text is None:
        return default_coords(p)
    try:
        values = tuple(integer(v.strip()) for v in text.split(","))
    except ValueError:
        raise UserError(
            f"--coords {text}: expected two comma-separated state indices I,J, e.g. 0,1"
        ) from None
    if (
        len(values) != 2
        or values[0] == values[1]
        or not all(0 <= v < p.n for v in values)
    ):
        raise UserError(
            f"--coords {text}: expected two distinct state indices in [0, {p.n}) "
            f"({p.label} has {p.n} states: {', '.join(state_names(p.system))})"
        )
    return values


def integrator(name: str) -> jc.Integrator:
    """``fixed``: one Tsit5 step per sample; ``adaptive``: the library's default."""
    return jc.Integrator.fixed_step() if name == "fixed" else jc.Integrator()
