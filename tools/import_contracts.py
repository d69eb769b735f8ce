"""An import-linter contract type of jaxcmsd's: applications use the public API.

``public_api`` (configured in ``pyproject.toml``): no module of the `source_modules`
packages imports a private module of the root package (one with a name component
starting with ``_``, such as ``jaxcmsd._rls`` or ``jaxcmsd._narx.model``) outside
its own package. The rule is by name, so a new private module is covered without
editing the contract. lint-imports runs from the repository's root, which puts
``tools`` on the import path.
"""

from typing import Any

import grimp
from importlinter import Contract, ContractCheck, fields, output


def _private(name: str) -> bool:
    return any(p.startswith("_") and not p.startswith("__") for p in name.split("."))


class PublicApiContract(Contract):
    """The `source_modules` packages import only public modules of the root package
    (their own package's modules aside)."""

    type_name = "public_api"

    source_modules = fields.ListField(subfield=fields.ModuleField())

    def check(
        self, graph: grimp.ImportGraph, verbose: bool, **kwargs: Any
    ) -> ContractCheck:
        broken = []
        for source in self.source_modules:  # type: ignore[attr-defined]
            package = source.name
            importers = {package} | graph.find_descendants(package)
            for importer in sorted(importers):
                for imported in sorted(
                    graph.find_modules_directly_imported_by(importer)
                ):
                    root = imported.split(".")[0]
                    if root != package.split(".")[0] or not _private(imported):
                        continue
                    if imported == package or imported.startswith(package + "."):
                        continue
                    lines = [
                        d["line_number"]
                        for d in graph.get_import_details(
                            importer=importer, imported=imported
                        )
                    ]
                    broken.append((importer, imported, lines))
        return ContractCheck(kept=not broken, warnings=[], metadata={"broken": broken})

    def render_broken_contract(self, check: ContractCheck) -> None:
        output.print_error(
            "Applications import private modules of the library:", bold=False
        )
        output.new_line()
        for importer, imported, lines in check.metadata["broken"]:
            output.print_error(
                f"- {importer} -> {imported} (l. {', '.join(map(str, lines))})"
            )
        output.new_line()
