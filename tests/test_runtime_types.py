"""The public API under jaxtyping's runtime checks (diffrax's habit): each script in
``tests/typechecked/`` runs in a fresh interpreter in which ``jaxcmsd`` is imported
through `jaxtyping.install_import_hook` with beartype, so every annotated function,
method and dataclass of the package checks its arguments' types, dtypes and shapes
(and its return) on every call. A wrong annotation, or a call that breaks one, fails
the script."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = sorted((Path(__file__).parent / "typechecked").glob("*.py"))

PRELUDE = """
import beartype
import jaxtyping

# Python ints where a float is annotated are accepted, as PEP 484 says.
_checker = "beartype.beartype(conf=beartype.BeartypeConf(is_pep484_tower=True))"
with jaxtyping.install_import_hook("jaxcmsd", _checker):
    import jaxcmsd
    import jaxcmsd.io
    import jaxcmsd.plot
    import jaxcmsd.systems
assert getattr(jaxcmsd.solve_dare, "__wrapped__", None) is not None, "not checked"
"""


def _run_checked(code: str, folder: Path) -> subprocess.CompletedProcess:
    """`code` after `PRELUDE` in a fresh interpreter, working in `folder`."""
    env = dict(os.environ, MPLBACKEND="Agg", JAXCMSD_TMP=str(folder))
    return subprocess.run(
        [sys.executable, "-c", PRELUDE + code], capture_output=True, text=True,
        env=env, cwd=folder, timeout=600,
    )  # fmt: skip


def test_there_are_scripts():
    assert len(SCRIPTS) >= 1


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.stem for s in SCRIPTS])
def test_the_public_api_under_runtime_type_checks(script, tmp_path):
    done = _run_checked(script.read_text(), tmp_path)
    assert done.returncode == 0, done.stderr[-6000:]


def test_the_hook_rejects_a_call_that_breaks_an_annotation(tmp_path):
    code = (
        "try:\n"
        "    jaxcmsd.RecursiveLeastSquares(forgetting='x')\n"
        "except jaxtyping.TypeCheckError:\n"
        "    pass\n"
        "else:\n"
        "    raise SystemExit('the hook let a string through as a forgetting factor')\n"
    )
    done = _run_checked(code, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
