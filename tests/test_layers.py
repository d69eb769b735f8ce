"""The package's layers (pyproject's import-linter contracts) hold: the contracts
pass, every module of jaxcmsd is in a layer, and no module imports private names of
a module in another layer."""

import ast
import pathlib
import shutil
import subprocess
import sys
import tomllib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "jaxcmsd"
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]


def _layers() -> list[list[str]]:
    contract = next(c for c in CONFIG["contracts"] if c["id"] == "layers")
    (container,) = contract["containers"]
    return [
        [f"{container}.{m.strip()}" for m in layer.replace("|", ":").split(":")]
        for layer in contract["layers"]
    ]


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer_of(module: str) -> int | None:
    for i, layer in enumerate(_layers()):
        if any(module == m or module.startswith(m + ".") for m in layer):
            return i
    return None


def _lint_imports(root: pathlib.Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports", path=str(pathlib.Path(sys.executable).parent))
    assert exe, "lint-imports (import-linter) is not installed: pip install -e '.[dev]'"
    return subprocess.run(
        [exe, "--config", str(root / "pyproject.toml"), "--no-cache"],
        cwd=root, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_import_linter_contracts_pass():
    out = _lint_imports(ROOT)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


def _copy(tmp_path: pathlib.Path) -> pathlib.Path:
    """The package, its configuration and the contract types, in `tmp_path`."""
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(PACKAGE, tmp_path / "jaxcmsd", ignore=ignore)
    shutil.copytree(ROOT / "tools", tmp_path / "tools", ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    return tmp_path


def test_a_module_in_no_layer_breaks_the_contracts(tmp_path):
    # The layers are exhaustive: a new module must be given its layer.
    root = _copy(tmp_path)
    (root / "jaxcmsd" / "_newcomer.py").write_text("X = 1\n")
    out = _lint_imports(root)
    assert out.returncode != 0 and "jaxcmsd._newcomer" in out.stdout, out.stdout


def test_an_application_importing_a_private_module_breaks_the_contracts(tmp_path):
    # By name: a private module added to the library is covered without an edit.
    root = _copy(tmp_path)
    with open(root / "jaxcmsd" / "paper" / "_constants.py", "a") as f:
        f.write("\nfrom jaxcmsd._narx import model as _model  # noqa\n")
    out = _lint_imports(root)
    assert out.returncode != 0, out.stdout
    assert "jaxcmsd.paper._constants -> jaxcmsd._narx.model" in out.stdout, out.stdout


def test_every_module_is_in_a_layer():
    modules = [_module_name(p) for p in PACKAGE.rglob("*.py")]
    outside = [m for m in modules if m != "jaxcmsd" and _layer_of(m) is None]
    assert not outside, f"modules in no layer of pyproject's contract: {outside}"


def _relative_target(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


@pytest.mark.parametrize(
    "path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT))
)
def test_no_private_names_imported_across_layers(path):
    module = _module_name(path)
    here = _layer_of(module)
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            target = _relative_target(module, path.name == "__init__.py", node)
        else:
            target = node.module or ""
        if not target.startswith("jaxcmsd"):
            continue
        if not node.module:  # `from . import _x as x`: a module, not a name in one
            continue
        private = [a.name for a in node.names if a.name.startswith("_")]
        private = [n for n in private if not n.startswith("__")]
        if private and target != "jaxcmsd":
            assert _layer_of(target) == here, (
                f"{module} imports private names {private} of {target}, in another "
                "layer: make the shared thing public in its module"
            )
