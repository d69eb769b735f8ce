"""Write `notebooks/NAME.ipynb` from `notebooks/src/NAME.py` (percent format).

The sources stay plain, linted Python; run from the repository root after editing one:
`.venv/bin/python tools/make_notebooks.py`. The test suite executes the notebooks.
"""

import re
from pathlib import Path

import nbformat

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


def main():
    for src in sorted(Path("notebooks/src").glob("*.py")):
        nb = nbformat.v4.new_notebook()
        nb.metadata["kernelspec"] = {
            "name": "python3",
            "display_name": "Python 3",
            "language": "python",
        }
        nb.cells = list(cells_of(src.read_text()))
        for i, cell in enumerate(nb.cells):
            cell.id = f"{src.stem}-{i:02d}"  # stable ids: regenerating changes nothing
        out = Path("notebooks") / f"{src.stem}.ipynb"
        nbformat.write(nb, out)
        print("wrote", out)


if __name__ == "__main__":
    main()
