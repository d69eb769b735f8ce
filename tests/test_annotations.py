"""Every public signature says what it takes: each parameter and return of a public
function, class or method of jaxcmsd is annotated, arrays with jaxtyping's dtypes and
shapes (``Float[ArrayLike, "n n"]``), never a bare ``jnp.ndarray`` or ``jax.Array``."""

import importlib
import inspect
import re
import typing
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import PUBLIC_MODULES, public_names

PACKAGE = Path(__file__).resolve().parents[1] / "jaxcmsd"

# Bare array types: an annotation naming one says neither dtype nor shape.
BARE = (jax.Array, np.ndarray)


def _own(obj) -> bool:
    return getattr(obj, "__module__", "").startswith("jaxcmsd")


def _signatures():
    """(qualified name, callable, whether its return must be annotated) for every
    public function and class of the public modules, and the public methods and
    properties those classes define themselves."""
    seen = set()
    for module_name in PUBLIC_MODULES:
        module = importlib.import_module(module_name)
        for name in public_names(module_name):
            obj = getattr(module, name)
            if id(obj) in seen or not _own(obj):
                continue
            seen.add(id(obj))
            if inspect.isclass(obj):
                yield f"{module_name}.{name}", obj, False
                for attr, member in vars(obj).items():
                    if attr.startswith("_"):
                        continue
                    if isinstance(member, property):
                        member = member.fget
                    elif isinstance(member, (staticmethod, classmethod)):
                        member = member.__func__
                    if inspect.isfunction(member):
                        yield f"{module_name}.{name}.{attr}", member, True
            elif inspect.isfunction(obj) or callable(obj) and _own(obj):
                yield f"{module_name}.{name}", obj, True


def _bare(annotation) -> bool:
    if annotation in BARE:
        return True
    return any(_bare(a) for a in typing.get_args(annotation))


def _problems():
    problems = []
    for qualname, obj, wants_return in _signatures():
        try:
            signature = inspect.signature(obj)
        except (TypeError, ValueError):
            continue
        for parameter in signature.parameters.values():
            if parameter.name in ("self", "cls"):
                continue
            if parameter.annotation is inspect.Parameter.empty:
                problems.append(f"{qualname}: parameter {parameter.name!r} unannotated")
            elif _bare(parameter.annotation):
                problems.append(f"{qualname}: parameter {parameter.name!r} is bare")
        if wants_return:
            if signature.return_annotation is inspect.Signature.empty:
                problems.append(f"{qualname}: return unannotated")
            elif _bare(signature.return_annotation):
                problems.append(f"{qualname}: return is a bare array")
    return problems


def test_every_public_signature_is_annotated():
    problems = _problems()
    assert not problems, f"{len(problems)} problems:\n" + "\n".join(problems)


def test_no_module_annotates_with_jnp_ndarray():
    offenders = [
        f"{path.relative_to(PACKAGE.parent)}:{i}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for i, line in enumerate(path.read_text().splitlines(), 1)
        if re.search(r"\bjnp\.ndarray\b", line)
    ]
    assert not offenders, offenders


@pytest.mark.parametrize(
    "annotation, bare", [(jax.Array, True), (jax.Array | None, True), (int, False)]
)
def test_the_bare_array_rule(annotation, bare):
    assert _bare(annotation) is bare
