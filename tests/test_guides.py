"""The code of the documentation runs: every ```python block of docs/getting-started.md
and docs/guides/*.md, page by page.

A page is one test. Its blocks run in order in one namespace (a fresh module, as a
script would), with the working directory a temporary one and matplotlib on its Agg
backend. Conventions the pages follow:

- ``<!-- test: replace "OLD" "NEW" -->`` on the line right before a block (several
  such lines may stand one above the other) replaces OLD by NEW in that block for the
  test only, e.g. to shrink a sweep. OLD must occur in the block: a replacement that
  no longer matches fails the page, so a stale one is caught. Inside the quotes,
  ``\\"`` is a quote and ``\\\\`` a backslash.
- A block whose first line is ``# needs: silverbox`` reads the Silverbox data from
  ``os.environ["SILVERBOX_CSV"]``, which the test sets to the file beside the
  repository (``tests/helpers.py``'s `silverbox_path`); when the file is missing the
  page is skipped from that block on, naming the file (under ``CI=true`` it fails).
- Blocks that must not run are fenced as ``text``, ``bash`` or ``console``.

Some pages also have checks of what their code computed (`CHECKS`), so that a page
whose example quietly stops doing what its prose says fails too.
"""

import re
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from helpers import silverbox_path

try:
    import matplotlib
except ImportError:  # the pages that plot need it; the others run without it
    matplotlib = None
else:
    matplotlib.use("Agg")

import jaxcmsd as jc

DOCS = Path(__file__).resolve().parents[1] / "docs"

_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")
_TEST_COMMENT = re.compile(r"^\s*<!--\s*test:(?P<body>.*?)-->\s*$")
_QUOTED = r'"((?:[^"\\]|\\.)*)"'
_REPLACE = re.compile(rf"^\s*replace\s+{_QUOTED}\s+{_QUOTED}\s*$")
_NEEDS = re.compile(r"^#\s*needs:\s*(?P<what>.+?)\s*$")


@dataclass
class Block:
    """One ```python block of a page: its code, the line of the page where the code
    starts (1-based), and the replacements of its test comments."""

    code: str
    line: int
    replacements: list[tuple[str, str]] = field(default_factory=list)

    @property
    def needs(self) -> str | None:
        first = self.code.lstrip("\n").split("\n", 1)[0]
        match = _NEEDS.match(first.strip())
        return match.group("what") if match else None

    def for_test(self) -> str:
        """The code with the replacements applied; a replacement whose OLD is not
        in the code raises `ValueError`."""
        code = self.code
        for old, new in self.replacements:
            if old not in code:
                raise ValueError(
                    f"the test comment before the block at line {self.line} "
                    f"replaces {old!r}, which is not in the block"
                )
            code = code.replace(old, new)
        return code


def _unquote(text: str) -> str:
    return re.sub(r"\\(.)", r"\1", text)


def parse_blocks(markdown: str) -> list[Block]:
    """The ```python blocks of a Markdown text, in order, with the replacements of
    the ``<!-- test: ... -->`` comments right above each. Raises `ValueError` for a
    test comment that is malformed or not right above a python block, and for an
    unclosed fence."""
    lines = markdown.split("\n")
    blocks: list[Block] = []
    pending: list[tuple[int, tuple[str, str]]] = []  # (line, replacement)
    i = 0
    while i < len(lines):
        line = lines[i]
        comment = _TEST_COMMENT.match(line)
        if comment:
            match = _REPLACE.match(comment.group("body"))
            if not match:
                raise ValueError(
                    f"line {i + 1}: a test comment must read "
                    f'<!-- test: replace "OLD" "NEW" -->, not {line.strip()!r}'
                )
            pending.append((i + 1, (_unquote(match[1]), _unquote(match[2]))))
            i += 1
            continue
        fence = _FENCE.match(line)
        if fence:
            indent, marker = fence.group("indent"), fence.group("fence")
            info = fence.group("info").strip()
            language = info.split()[0].lower() if info else ""
            close = re.compile(rf"^[ \t]*{re.escape(marker[0])}{{{len(marker)},}}\s*$")
            j = i + 1
            while j < len(lines) and not close.match(lines[j]):
                j += 1
            if j == len(lines):
                raise ValueError(f"line {i + 1}: a code fence that is never closed")
            if language in ("python", "py"):
                body = [
                    text[len(indent) :] if text.startswith(indent) else text.lstrip()
                    for text in lines[i + 1 : j]
                ]
                blocks.append(
                    Block("\n".join(body) + "\n", i + 2, [r for _, r in pending])
                )
            elif pending:
                kind = language or "plain"
                raise ValueError(
                    f"line {pending[0][0]}: a test comment above a {kind} block, "
                    "which does not run"
                )
            pending = []
            i = j + 1
            continue
        if pending:
            raise ValueError(
                f"line {pending[0][0]}: a test comment must be on the line right "
                "before a ```python block"
            )
        i += 1
    if pending:
        raise ValueError(f"line {pending[0][0]}: a test comment after the last block")
    return blocks


def _pages() -> list[Path]:
    pages = [DOCS / "getting-started.md", *sorted((DOCS / "guides").glob("*.md"))]
    return [p for p in pages if p.is_file()]


def _page_id(page: Path) -> str:
    return page.relative_to(DOCS).as_posix()


# --- what some pages' code must have computed --------------------------------------


def _check_your_own_system(ns):
    assert 0.0 < float(ns["roa"].fraction) <= 1.0
    assert float(ns["tuned"].best_loss) <= float(ns["tuned"].history.loss[0])


def _check_greybox(ns):
    fit = ns["fit"]
    assert jc.status_name(fit.status) == "success"
    assert 0 < float(fit.stderr["m2"]) < 0.05 and fit.identifiability.weak() == []


CHECKS = {
    "guides/your-own-system.md": _check_your_own_system,
    "guides/greybox.md": _check_greybox,
}

#: Pages whose code takes more than about 40 s here (deselected by default).
SLOW: set[str] = set()


def _params():
    params = []
    for page in _pages():
        page_id = _page_id(page)
        try:
            has_code = bool(parse_blocks(page.read_text()))
        except ValueError:
            has_code = True  # run it, so that the test says what is wrong
        if has_code:
            marks = [pytest.mark.slow] if page_id in SLOW else []
            params.append(pytest.param(page, id=page_id, marks=marks))
    return params


def run_page(page: Path, monkeypatch, tmp_path) -> dict:
    """Run the python blocks of `page` in order in one fresh module, in `tmp_path`;
    returns the module's namespace."""
    blocks = parse_blocks(page.read_text())
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    module = types.ModuleType(f"docs_page_{page.stem.replace('-', '_')}")
    module.__file__ = str(page)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    namespace = module.__dict__
    try:
        for block in blocks:
            if block.needs == "silverbox":
                monkeypatch.setenv("SILVERBOX_CSV", str(silverbox_path()))
            elif block.needs is not None:
                raise ValueError(
                    f"{_page_id(page)}, line {block.line}: unknown need {block.needs!r}"
                )
            # Padded so that a traceback names the page's own line numbers.
            code = "\n" * (block.line - 1) + block.for_test()
            exec(compile(code, str(page), "exec"), namespace)
    finally:
        if "matplotlib.pyplot" in sys.modules:
            sys.modules["matplotlib.pyplot"].close("all")
    return namespace


@pytest.mark.parametrize("page", _params())
def test_page_code_runs(page, monkeypatch, tmp_path):
    namespace = run_page(page, monkeypatch, tmp_path)
    check = CHECKS.get(_page_id(page))
    if check is not None:
        check(namespace)


def test_every_page_parses():
    """Every page's test comments are well formed and still match their blocks (so
    that a stale one is caught without running the slow pages)."""
    for page in _pages():
        for block in parse_blocks(page.read_text()):
            block.for_test()
    assert set(CHECKS) | SLOW <= {_page_id(p) for p in _pages()}


_SAMPLE = """# A page

Text with `inline` code.

```python
x = 1
```

<!-- test: replace "10**7" "20" -->
<!-- test: replace "say \\"hi\\"" "say \\"ho\\"" -->
```python
n = 10**7  # say "hi"
```

```bash
not python
```

- a list item:

    ```python
    # needs: silverbox
    y = x + 1
    ```
"""


def test_the_parser_finds_blocks_and_replacements():
    blocks = parse_blocks(_SAMPLE)
    assert [b.code for b in blocks] == [
        "x = 1\n",
        'n = 10**7  # say "hi"\n',
        "# needs: silverbox\ny = x + 1\n",
    ]
    assert [b.line for b in blocks] == [6, 12, 22]
    assert blocks[0].replacements == [] and blocks[0].needs is None
    assert blocks[1].replacements == [("10**7", "20"), ('say "hi"', 'say "ho"')]
    assert blocks[1].for_test() == 'n = 20  # say "ho"\n'
    assert blocks[2].needs == "silverbox"
    stale = Block("n = 10**6\n", 1, [("10**7", "20")])
    with pytest.raises(ValueError, match="not in the block"):
        stale.for_test()
    for bad in (
        '<!-- test: replace "a" -->\n```python\na\n```\n',  # malformed
        '<!-- test: replace "a" "b" -->\n\n```python\na\n```\n',  # not right above
        '<!-- test: replace "a" "b" -->\n```bash\na\n```\n',  # above a block not run
        '```python\na\n```\n<!-- test: replace "a" "b" -->\n',  # after the last
        "```python\na\n",  # unclosed
    ):
        with pytest.raises(ValueError):
            parse_blocks(bad)
