"""Write `notebooks/NAME.ipynb` from `notebooks/src/NAME.py` (percent format).

The sources stay plain, linted Python; run from the repository root after editing one:

    .venv/bin/python tools/make_notebooks.py --execute            # all eight
    .venv/bin/python tools/make_notebooks.py --execute 05_silverbox

`--execute` runs each notebook with nbclient (working directory `notebooks/`,
matplotlib's inline backend, so every figure becomes a PNG output) and writes it with
its outputs: the committed notebooks carry them, so the documentation site shows the
plots without running anything (mkdocs-jupyter renders with `execute: false`). It
needs the Silverbox data (`../shared/data/silverbox/SNLS80mV.csv`, or the file named
by `SILVERBOX_CSV`) for notebooks 05 and 06. Without `--execute` the notebooks are
written without outputs (quick, for checking a source edit; do not commit those).

What changes between two executions is only what the notebooks print that varies
(timings): cell ids are derived from the file name and position, execution timings
are not recorded, and the kernel's version numbers are left out of the metadata.
The test suite checks that each notebook's cells are its source's and that it has
outputs, and executes the notebooks (slow tests).
"""

import argparse
import os
import re
import sys
import time
from pathlib import Path

import nbformat

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
SILVERBOX_CSV = ROOT / ".." / "shared" / "data" / "silverbox" / "SNLS80mV.csv"
NEEDS_SILVERBOX = ("05_silverbox", "06_greybox")

MARKER = re.compile(r"^# %%(.*)$", re.MULTILINE)


def cells_of(source: str):
    parts = MARKER.split(source)
    # parts = [preamble, tag1, body1, tag2, body2, ...]
    for tag, body in zip(parts[1::2], parts[2::2]):
        body = body.strip("\n")
        if "[markdown]" in tag:
            text = "\n".join(
                line.removeprefix("#").removeprefix(" ") for line in body.splitlines()
            )
            yield nbformat.v4.new_markdown_cell(text)
        elif body:
            yield nbformat.v4.new_code_cell(body)


def notebook_of(src: Path):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nb.cells = list(cells_of(src.read_text()))
    for i, cell in enumerate(nb.cells):
        cell.id = f"{src.stem}-{i:02d}"  # stable ids: regenerating changes nothing
    return nb


def silverbox_csv() -> Path:
    path = Path(os.environ.get("SILVERBOX_CSV", SILVERBOX_CSV)).resolve()
    if not path.is_file():
        sys.exit(
            f"make_notebooks: {path} is missing: notebooks"
            f" {' and '.join(NEEDS_SILVERBOX)} need the Silverbox data to be executed"
            " (set SILVERBOX_CSV to its file)"
        )
    return path


def execute(nb, name: str):
    """Run `nb` in a fresh kernel (cwd `notebooks/`) and make its metadata stable."""
    import nbclient

    env = {"SILVERBOX_CSV": str(silverbox_csv())} if name in NEEDS_SILVERBOX else {}
    # The inline backend (ipykernel's default, unless MPLBACKEND says otherwise)
    # turns each figure into a PNG output; run on the CPU so the outputs do not
    # depend on an accelerator being there.
    env |= {"MPLBACKEND": "module://matplotlib_inline.backend_inline"}
    env.setdefault("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits this process's environment
    try:
        # coalesce_streams: one stdout and one stderr output per cell, carriage
        # returns applied (a progress bar shows its last state, as in Jupyter).
        nbclient.NotebookClient(
            nb,
            timeout=1200,
            kernel_name="python3",
            record_timing=False,
            coalesce_streams=True,
        ).execute(cwd=str(NOTEBOOKS))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    errors = [
        o for c in nb.cells for o in c.get("outputs", []) if o.output_type == "error"
    ]
    if errors:
        sys.exit(f"make_notebooks: {name} raised {errors[0].ename}: {errors[0].evalue}")
    # Keep what renders the notebook (the language's name and lexer), drop the
    # kernel's and Python's version numbers.
    info = nb.metadata.get("language_info", {})
    nb.metadata["language_info"] = {
        k: info[k] for k in ("name", "pygments_lexer", "file_extension") if k in info
    }
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
    return nb


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "names",
        nargs="*",
        help="which notebooks (e.g. 05_silverbox); all by default",
    )
    parser.add_argument(
        "--execute",
        action="store_true",
        help="execute each notebook and write it with its outputs",
    )
    args = parser.parse_args(argv)
    sources = sorted((NOTEBOOKS / "src").glob("*.py"))
    if args.names:
        known = {s.stem: s for s in sources}
        unknown = [n for n in args.names if n not in known]
        if unknown:
            parser.error(f"no notebooks/src/{unknown[0]}.py")
        sources = [known[n] for n in args.names]
    for src in sources:
        nb = notebook_of(src)
        out = NOTEBOOKS / f"{src.stem}.ipynb"
        if args.execute:
            t0 = time.perf_counter()
            execute(nb, src.stem)
            took = f" (executed in {time.perf_counter() - t0:.0f} s)"
        else:
            took = " (without outputs)"
        nbformat.write(nb, out)
        print(f"wrote {out.relative_to(ROOT)}{took}", flush=True)


if __name__ == "__main__":
    main()
