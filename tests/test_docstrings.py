"""Every public name of cosim, controllers and fmus has a docstring: the API reference (docs/build_api.py)
is generated from them, so a name without one is a hole in the reference.

Public: a module-level function or class not starting with "_" and defined in that module (not
re-imported), and a method or property not starting with "_" defined in the body of such a class.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import inspect
import pkgutil
import re
import sys
import textwrap
from pathlib import Path
from types import ModuleType

import pytest

PACKAGES = ("cosim", "controllers", "fmus")
SKIP_MODULES = {"cosim.__main__"}   # runs the CLI when imported

# Names lacking a docstring in files other helpers were rewriting when this test was added (issue 28);
# the lead empties this list once those branches are merged. Exact names only, no patterns.
ALLOWED_MISSING: frozenset[str] = frozenset({
})


def package_modules(package: str) -> list[ModuleType]:
    """The package and every module below it, imported (SKIP_MODULES left out)."""
    root = importlib.import_module(package)
    names = [m.name for m in pkgutil.walk_packages(root.__path__, package + ".")]
    return [root] + [importlib.import_module(n) for n in sorted(names) if n not in SKIP_MODULES]


def _has_own_doc(obj: object) -> bool:
    """True when obj carries a docstring of its own (not the signature dataclasses write in its place)."""
    doc = getattr(obj, "__doc__", None)
    if not doc or not doc.strip():
        return False
    if isinstance(obj, type) and dataclasses.is_dataclass(obj):
        return not doc.startswith(obj.__name__ + "(")   # dataclasses' stand-in: "Name(field: type, ...)"
    return True


def _members(cls: type) -> list[tuple[str, object]]:
    """Public methods and properties defined in the body of cls (inherited ones are their class's)."""
    found = []
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(member, (staticmethod, classmethod)):
            member = member.__func__
        if inspect.isfunction(member) or isinstance(member, (property, functools.cached_property)):
            found.append((name, member))
    return found


def missing_docstrings(module: ModuleType) -> list[str]:
    """Qualified names of module's public functions, classes, methods and properties without a docstring."""
    missing = []
    for name, obj in vars(module).items():
        # callable, not only functions and classes: pytest fixtures are FixtureFunctionDefinition objects
        if name.startswith("_") or not callable(obj) or getattr(obj, "__module__", None) != module.__name__:
            continue                                       # re-imported: checked where it is defined
        qualified = f"{module.__name__}.{name}"
        if not _has_own_doc(obj):
            missing.append(qualified)
        if inspect.isclass(obj):
            missing += [f"{qualified}.{m}" for m, member in _members(obj) if not _has_own_doc(member)]
    return missing


def all_missing() -> list[str]:
    """missing_docstrings over every module of PACKAGES."""
    return [name for package in PACKAGES for module in package_modules(package)
            for name in missing_docstrings(module)]


def test_every_public_name_has_a_docstring():
    missing = all_missing()
    unexpected = sorted(set(missing) - ALLOWED_MISSING)
    assert not unexpected, "public names without a docstring:\n  " + "\n  ".join(unexpected)


def test_allow_list_names_only_undocumented_names():
    # An allow-list entry whose name got its docstring (or was renamed) must leave the list.
    stale = sorted(ALLOWED_MISSING - set(all_missing()))
    assert not stale, f"documented now, remove from ALLOWED_MISSING: {stale}"


def test_walk_covers_the_three_packages_as_the_reference_does():
    names = [m.__name__ for package in PACKAGES for m in package_modules(package)]
    assert {"cosim.master", "cosim.plants.fmu", "controllers.mpc", "fmus.model"} <= set(names)
    assert "cosim.__main__" not in names and not any(n.startswith("scenarios") for n in names)
    # docs/build_api.py finds its pages on disk without importing; it must render the modules checked here
    script = Path(__file__).parents[1] / "docs" / "build_api.py"
    spec = importlib.util.spec_from_file_location("build_api", script)
    build_api = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build_api)
    assert sorted(build_api.module_names()) == sorted(names)


def test_guide_links_name_objects_of_the_reference():
    # docs/api.md links into the generated pages as api/<module>.html#<module>.<name>: each must exist
    guide = (Path(__file__).parents[1] / "docs" / "api.md").read_text()
    links = re.findall(r"\]\(api/([\w.]+)\.html(?:#([\w.]+))?\)", guide)
    assert len(links) > 20
    for module_name, anchor in links:
        module = importlib.import_module(module_name)
        if anchor:
            assert anchor.startswith(module_name + "."), anchor
            obj = module
            for part in anchor[len(module_name) + 1:].split("."):
                obj = getattr(obj, part)      # AttributeError names the stale link


@pytest.fixture
def toy_package(tmp_path, monkeypatch):
    """A package `toydoc` whose module mixes documented and undocumented public names."""
    pkg = tmp_path / "toydoc"
    pkg.mkdir()
    (pkg / "__init__.py").write_text('"""Toy package."""\n')
    (pkg / "mod.py").write_text(textwrap.dedent('''\
        """Toy module."""
        import dataclasses
        from os.path import join                        # re-imported: not this module's name
        import pytest

        @pytest.fixture
        def fixture_without_doc():
            pass

        def documented():
            """Has one."""

        def bare():
            pass

        def _private():
            pass

        @dataclasses.dataclass
        class Record:
            x: float

        class Thing:
            """Documented class."""
            def run(self):
                pass
            def ok(self):
                """Has one."""
            @property
            def size(self):
                return 1
            @staticmethod
            def make():
                pass
            def __repr__(self):
                return "Thing"
        '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "toydoc"
    for name in [n for n in sys.modules if n == "toydoc" or n.startswith("toydoc.")]:
        del sys.modules[name]


def test_checker_names_each_undocumented_public_name(toy_package):
    modules = {m.__name__: m for m in package_modules(toy_package)}
    assert set(modules) == {"toydoc", "toydoc.mod"}
    assert missing_docstrings(modules["toydoc"]) == []
    assert sorted(missing_docstrings(modules["toydoc.mod"])) == [
        "toydoc.mod.Record", "toydoc.mod.Thing.make", "toydoc.mod.Thing.run", "toydoc.mod.Thing.size",
        "toydoc.mod.bare", "toydoc.mod.fixture_without_doc"]


def test_the_suite_test_fails_on_a_name_without_docstring(monkeypatch):
    from cosim import results
    undocumented = type("Undocumented", (), {"__module__": results.__name__})
    monkeypatch.setattr(results, "Undocumented", undocumented, raising=False)
    with pytest.raises(AssertionError, match=r"cosim\.results\.Undocumented"):
        test_every_public_name_has_a_docstring()
