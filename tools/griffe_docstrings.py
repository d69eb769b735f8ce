"""A griffe extension for the API reference (mkdocs.yml, mkdocstrings' `extensions`).

The site imports jaxcmsd (`force_inspection: true`) to see its signatures, equinox
modules and re-exports, but inspection reads a constant's docstring from its *value*:
`jaxcmsd.SUCCESS`, an `int`, would be documented by `int.__doc__`, and a field of an
equinox module with a default (`rtol: float = 1e-6`) by `float.__doc__`. This
extension, once the package is loaded, gives every such attribute the docstring its
source gives it instead: a string literal right after the assignment, or a `#:`
comment on the lines right above it (or at its end), found by a second, static load
of the package that follows the re-exports to where the name is defined (a failure
there fails the build); where the source says nothing, the borrowed docstring is
dropped. It also drops `__init__` docstrings that are `object.__init__`'s
("Initialize self. See help(type(self))...", which equinox's generated `__init__`
carries), and gives a method that overrides a documented one without a docstring of
its own (`vector_field`, `step`) the docstring of the method it overrides. Bases are
shown by their public paths.
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

import griffe

_INIT_DOC = object.__init__.__doc__


def _comment_docstring(obj: griffe.Object) -> str | None:
    """The `#:` comment of an assignment: the lines right above it, or at its end."""
    if obj.lineno is None or obj.filepath is None:
        return None
    try:
        lines = Path(obj.filepath).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError, TypeError):
        return None
    index = obj.lineno - 1
    if not 0 <= index < len(lines):
        return None
    _, found, after = lines[index].partition("#:")
    if found:
        return after.strip() or None
    above = []
    index -= 1
    while index >= 0 and lines[index].lstrip().startswith("#:"):
        above.append(lines[index].lstrip()[2:].strip())
        index -= 1
    return "\n".join(reversed(above)) or None


def _source_object(static: griffe.Module, path: str) -> griffe.Object | None:
    """The object at `path` in the static load, re-exports followed to where it is
    defined."""
    obj = static
    try:
        for part in path.split(".")[1:]:
            obj = obj.get_member(part)
            if obj.is_alias:
                obj = obj.final_target
    except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError):
        return None
    return obj


def _source_docstring(obj: griffe.Object) -> str | None:
    """The docstring the source gives `obj` (static): a string or a `#:` comment."""
    if obj.docstring is not None and obj.docstring.value.strip():
        return obj.docstring.value
    return _comment_docstring(obj)


def _public_path(obj) -> str | None:
    """The shortest public dotted path under which `obj` (a class) is importable."""
    parts = getattr(obj, "__module__", "").split(".")
    name = getattr(obj, "__qualname__", "")
    if name.startswith("_"):
        return None
    for i in range(1, len(parts) + 1):
        if any(part.startswith("_") for part in parts[:i]):
            break
        module = sys.modules.get(".".join(parts[:i]))
        if module is not None and getattr(module, name, None) is obj:
            return f"{'.'.join(parts[:i])}.{name}"
    return None


def _walk(obj: griffe.Object):
    for member in list(obj.members.values()):
        if member.is_alias:
            continue
        yield member
        if member.is_module or member.is_class:
            yield from _walk(member)


class SourceDocstrings(griffe.Extension):
    """Attributes documented by their source, not by their value's type."""

    def on_attribute_instance(self, *, node, attr: griffe.Attribute, **kwargs):
        # Inspection read the value's `__doc__`: that of its type, not the attribute's.
        try:
            doc = type(node.obj).__doc__
            borrowed = isinstance(doc, str) and attr.docstring is not None
            borrowed = borrowed and attr.docstring.value == inspect.cleandoc(doc)
        except Exception:  # an exotic object: leave it as inspected
            borrowed = False
        if borrowed:
            attr.docstring = None

    def on_class_instance(self, *, node, cls: griffe.Class, **kwargs):
        # Bases by their public path (``jaxcmsd.AbstractSystem``, ``equinox.Module``),
        # not the private module that defines them (``jaxcmsd._system...``).
        bases = [b for b in node.obj.__bases__ if b is not object]
        if len(bases) == len(cls.bases):
            # A private base (``_Composed``) by its first public ancestor.
            public = [
                next(filter(None, map(_public_path, b.__mro__)), None) or str(old)
                for b, old in zip(bases, cls.bases)
            ]
            cls.bases = public

    def on_function_instance(self, *, node, func: griffe.Function, **kwargs):
        # A method that overrides a documented one without a docstring of its own
        # (`vector_field`, `step`, ...) is documented by the method it overrides.
        if func.docstring is not None or node.parent is None:
            return
        cls = node.parent.obj
        if not isinstance(cls, type):
            return
        for base in cls.__mro__[1:]:
            doc = getattr(base.__dict__.get(func.name), "__doc__", None)
            if isinstance(doc, str) and doc.strip() and base is not object:
                func.docstring = griffe.Docstring(
                    inspect.cleandoc(doc),
                    parent=func,
                    parser=kwargs["agent"].docstring_parser,
                    parser_options=kwargs["agent"].docstring_options,
                )
                return

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs):
        if pkg.filepath is None:
            return
        filepath = pkg.filepath[0] if isinstance(pkg.filepath, list) else pkg.filepath
        # A failed static load fails the build: the constants would silently lose
        # their docstrings otherwise.
        static = griffe.load(
            pkg.name,
            search_paths=[str(Path(filepath).parent.parent)],
            force_inspection=False,
            resolve_aliases=True,
            resolve_external=False,
        )
        for obj in _walk(pkg):
            source = None
            if static is not None and obj.is_attribute:
                source = _source_object(static, obj.path)
            if obj.is_attribute and source is not None and " at 0x" in str(obj.value):
                # A repr with a memory address (``<function f at 0x...>``) changes
                # from build to build: the source's expression instead.
                obj.value = source.value
            if obj.is_attribute and obj.docstring is None:
                text = _source_docstring(source) if source is not None else None
                if text is None:
                    obj.docstring = None
                else:
                    obj.docstring = griffe.Docstring(
                        text,
                        parent=obj,
                        parser=loader.docstring_parser,
                        parser_options=loader.docstring_options,
                    )
            elif (
                obj.is_function
                and obj.name == "__init__"
                and obj.docstring is not None
                and obj.docstring.value == inspect.cleandoc(_INIT_DOC)
            ):
                obj.docstring = None
