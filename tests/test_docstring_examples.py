"""The examples in the public docstrings run: every ```python block in the docstring
of a public name (and of its public methods), each in a fresh namespace, with the
working directory a temporary one. An example that no longer matches the API fails
here, not in a user's notebook."""

import importlib
import inspect
import re

import pytest
from helpers import PUBLIC_MODULES, public_names

#: Examples not run here, and why.
NOT_RUN = {
    # The whole reproduction (about a minute at its quick sizes): the command-line
    # test of `jaxcmsd reproduce --quick` runs the same code.
    "jaxcmsd.paper.reproduce": "covered by test_notebooks_and_cli",
    # Switches on the persistent compilation cache for the rest of the process.
    "jaxcmsd.enable_compilation_cache": "changes the process's JAX configuration",
}

BLOCK = re.compile(r"```python\n(.*?)```", re.S)


def _members(obj):
    """A class's own public methods and properties (and `__call__`)."""
    for key, value in vars(obj).items():
        if key.startswith("_") and key != "__call__":
            continue
        if isinstance(value, (classmethod, staticmethod)):
            value = value.__func__
        if isinstance(value, property):
            value = value.fget
        if callable(value):
            yield key, value


def examples() -> list[tuple[str, int, str]]:
    """`(path, index, code)` for every example of a public docstring, once per
    object (a name re-exported under two modules counts once)."""
    found, seen = [], set()
    for module_name in PUBLIC_MODULES:
        module = importlib.import_module(module_name)
        for name in public_names(module_name):
            obj = getattr(module, name)
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            targets = [(f"{module_name}.{name}", obj)]
            if inspect.isclass(obj):
                targets += [
                    (f"{module_name}.{name}.{key}", member)
                    for key, member in _members(obj)
                ]
            for path, target in targets:
                doc = target.__doc__ if isinstance(target.__doc__, str) else ""
                if inspect.isclass(obj) and target is obj and doc == type.__doc__:
                    continue
                for i, code in enumerate(BLOCK.findall(inspect.cleandoc(doc))):
                    found.append((path, i, code))
    return found


EXAMPLES = examples()


def test_the_main_entry_points_have_examples():
    have = {path for path, _, _ in EXAMPLES}
    main = {
        "jaxcmsd.identify", "jaxcmsd.rls", "jaxcmsd.fit_narx",
        "jaxcmsd.fit_parameters", "jaxcmsd.solve_dare", "jaxcmsd.dlqr",
        "jaxcmsd.kronecker_gains", "jaxcmsd.simulate_plant", "jaxcmsd.rollout_plant",
        "jaxcmsd.sweep", "jaxcmsd.stream_sweep", "jaxcmsd.tune_qr",
        "jaxcmsd.region_of_attraction", "jaxcmsd.kalman_filter",
        "jaxcmsd.AdaptiveLQR", "jaxcmsd.OutputFeedback", "jaxcmsd.paper.reproduce",
    }  # fmt: skip
    assert main <= have, sorted(main - have)


@pytest.mark.parametrize(
    "path, index, code",
    [e for e in EXAMPLES if e[0] not in NOT_RUN],
    ids=[f"{p}[{i}]" for p, i, _ in EXAMPLES if p not in NOT_RUN],
)
def test_docstring_example_runs(path, index, code, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, f"<docstring of {path}>", "exec"), {"__name__": "__example__"})


def test_every_skipped_example_exists():
    # A stale entry of NOT_RUN would hide nothing and say something false.
    have = {path for path, _, _ in EXAMPLES}
    assert set(NOT_RUN) <= have, sorted(set(NOT_RUN) - have)
