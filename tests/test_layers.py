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
    layers = next(c for c in CONFIG["contracts"] if c["id"] == "layers")["layers"]
    return [[m.strip() for m in layer.replace("|", ":").split(":")] for layer in layers]


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer_of(module: str) -> int | None:
    for i, layer in enumerate(_layers()):
        if any(module == m or module.startswith(m + ".") for m in layer):
            return i
    return None


def test_import_linter_contracts_pass():
    exe = shutil.which("lint-imports", path=str(pathlib.Path(sys.executable).parent))
    assert exe, "lint-imports (import-linter) is not installed: pip install -e '.[dev]'"
    out = subprocess.run(
        [exe, "--config", str(ROOT / "pyproject.toml")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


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
