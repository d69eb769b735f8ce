"""The documentation: the README's quick example runs, the README stays one screen
without a lab notebook in it, the site builds with `mkdocs build --strict`, and every
public name of the package is rendered in the API reference."""

import importlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import PUBLIC_MODULES, public_names, readme_python

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
API = ROOT / "docs" / "api"


def directives() -> dict[str, Path]:
    """Every `::: path` directive of the API pages, with its page."""
    found = {}
    for page in sorted(API.glob("*.md")):
        for path in re.findall(r"^::: *([\w.]+)", page.read_text(), re.MULTILINE):
            found[path] = page
    return found


def resolve(path: str):
    """The object a dotted path names: the longest importable module prefix, then
    attributes."""
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(path)


def test_the_readme_quick_example_runs_in_float32_and_every_run_settles(tmp_path):
    # In a fresh process: the suite runs in 64-bit mode, the example (as a user
    # runs it) in JAX's default float32.
    code = readme_python("<!-- quick example -->", "\n## ")
    lines = code.strip().splitlines()
    assert len(lines) <= 25, f"the quick example has {len(lines)} lines (at most 25)"
    check = (
        "\nimport json\n"
        "print('CHECK', json.dumps({'summary': jc.summarise(result),"
        " 'dtype': str(model.A[0].dtype), 'shape': list(model.A[0].shape)}))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_ENABLE_X64")}
    done = subprocess.run(
        [sys.executable, "-c", code + check],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    line = [s for s in done.stdout.splitlines() if s.startswith("CHECK ")][-1]
    got = json.loads(line[len("CHECK ") :])
    assert got["dtype"] == "float32" and got["shape"] == [2, 2], got
    assert got["summary"]["n"] == 256
    # The cubic design brings every run of the +-1.5 box to rest on the true plant.
    assert got["summary"]["success_rate"] == 1.0, got


def lab_notebook_marks(text: str) -> list[str]:
    """What belongs in benchmarks/ or CHANGELOG.md, not in a user's page: dates,
    commit hashes (7 to 40 hex digits with a digit and a letter) and issue numbers."""
    marks = re.findall(r"\b20\d\d-\d\d-\d\d\b|\(#\d+\)|\bissue[ -]\d+", text)
    marks += [
        h
        for h in re.findall(r"\b[0-9a-f]{7,40}\b", text)
        if re.search(r"\d", h) and re.search(r"[a-f]", h)
    ]
    return marks


def test_lab_notebook_marks_are_found():
    text = "measured 2026-12-24 at 9e8154d (#37), see issue 12; dt = 0.0016384"
    assert lab_notebook_marks(text) == ["2026-12-24", "(#37)", "issue 12", "9e8154d"]


def test_the_readme_is_one_screen_with_no_lab_notebook():
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (at most 150)"
    assert not lab_notebook_marks(text), lab_notebook_marks(text)


def test_the_readme_links_point_at_files_and_headings_that_exist():
    from markdown.extensions.toc import slugify

    text = README.read_text()
    missing = []
    for target, anchor in re.findall(r"\]\(([^)#\s]+)(?:#([^)]*))?\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        if not (ROOT / target).exists():
            missing.append(target)
        elif anchor:
            headings = re.findall(r"^#+ (.+)$", (ROOT / target).read_text(), re.M)
            slugs = {slugify(h.replace("`", ""), "-") for h in headings}
            if anchor not in slugs:
                missing.append(f"{target}#{anchor}")
    assert not missing, f"README links to missing files or headings: {missing}"


def test_the_ci_script_runs_exactly_the_readme_test_command():
    readme = README.read_text()
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in readme, ci


def test_every_public_name_is_rendered_in_the_api_reference():
    found = directives()
    by_leaf = {}
    for path in found:
        by_leaf.setdefault(path.rsplit(".", 1)[-1], []).append(path)
    missing = []
    for module_name in PUBLIC_MODULES:
        module = importlib.import_module(module_name)
        for name in public_names(module_name):
            obj = getattr(module, name)
            paths = by_leaf.get(name, [])
            if not any(resolve(p) is obj for p in paths):
                missing.append(f"{module_name}.{name}")
    assert not missing, f"{len(missing)} public names not in docs/api: {missing}"


def test_every_api_directive_names_a_public_object():
    # A directive for a private or stale name would document what users cannot use.
    bad = []
    for path in directives():
        if any(part.startswith("_") for part in path.split(".")):
            bad.append(path)
            continue
        try:
            resolve(path)
        except (ImportError, AttributeError):
            bad.append(path)
    assert not bad, bad


def test_the_public_name_rule_excludes_imported_modules():
    # The coverage test is only as good as its idea of a public name.
    assert "np" not in public_names("jaxcmsd.io")
    assert "os" not in public_names("jaxcmsd.io")
    assert "atomic_write" in public_names("jaxcmsd.io")
    assert "io" not in public_names("jaxcmsd")
    assert "solve_dare" in public_names("jaxcmsd")


def test_the_site_builds_with_strict(tmp_path):
    pytest.importorskip("mkdocs", reason="the docs extra (mkdocs) is not installed")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", JAX_PLATFORMS="cpu")
    site = tmp_path / "site"
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-8000:]
    # Spot checks that the build rendered what the nav promises.
    assert (site / "api" / "control" / "index.html").is_file()
    html = (site / "api" / "control" / "index.html").read_text()
    assert 'id="jaxcmsd.solve_dare"' in html
    notebook = (site / "examples" / "04_your_own_system" / "index.html").read_text()
    assert "<img" in notebook, "the example notebooks are rendered without their plots"


def test_the_guides_and_reference_hold_no_dated_measurements():
    # Measurements live in benchmarks/ (and the generated docs/benchmarks.md),
    # history in CHANGELOG.md; the other pages say how to use the library.
    pages = [ROOT / "docs" / "index.md", ROOT / "docs" / "getting-started.md"]
    pages += sorted((ROOT / "docs" / "guides").glob("*.md"))
    pages += sorted((ROOT / "docs" / "api").glob("*.md"))
    found = {
        str(page.relative_to(ROOT)): lab_notebook_marks(page.read_text())
        for page in pages
    }
    assert not any(found.values()), {k: v for k, v in found.items() if v}
