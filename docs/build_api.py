"""Build the API reference of cosim, controllers and fmus from their docstrings into docs/api/ (HTML).

    pip install -e '.[docs]'
    python3 docs/build_api.py            # then open docs/api/index.html

mkdocs + mkdocstrings read the source statically (nothing is imported, no FMU is built), one page per
module; the generated HTML is not committed (.gitignore), the docstrings are the source of truth.
"""
from __future__ import annotations

import argparse
import ast
import json
import pkgutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cosim", "controllers", "fmus")
SKIP_MODULES = {"cosim.__main__"}   # the `python -m cosim` shim, not API

# mkdocstrings' Python handler: our docstrings are prose ("name: meaning" paragraphs), not Google or NumPy
# sections, so they are rendered as written (docstring_style None); attribute values are implementation.
HANDLER_OPTIONS = {
    "docstring_style": None,
    "members_order": "source",
    "merge_init_into_class": True,
    "separate_signature": True,
    "show_signature_annotations": True,
    "show_attribute_values": False,
    "show_source": False,
    "show_if_no_docstring": True,
}


def module_names() -> list[str]:
    """Every module of PACKAGES, found on disk (pkgutil, without importing), SKIP_MODULES left out."""
    names = []

    def walk(path: Path, prefix: str) -> None:
        for info in sorted(pkgutil.iter_modules([str(path)]), key=lambda i: i.name):
            name = f"{prefix}.{info.name}"
            if name not in SKIP_MODULES:
                names.append(name)
            if info.ispkg:
                walk(path / info.name, name)

    for package in PACKAGES:
        names.append(package)
        walk(ROOT / package, package)
    return names


def summary(module: str) -> str:
    """First line of the module's docstring, read with ast (the module is not imported)."""
    path = ROOT.joinpath(*module.split("."))
    source = (path / "__init__.py") if path.is_dir() else path.with_suffix(".py")
    doc = ast.get_docstring(ast.parse(source.read_text()))
    return doc.splitlines()[0] if doc else ""


def write_sources(docs_dir: Path, modules: list[str]) -> dict:
    """One stub page per module (`::: module`), an index with each module's summary; returns the config."""
    index = ["# empc-cosim API reference", "",
             "Generated from the docstrings by `python3 docs/build_api.py`. How the objects fit together: "
             "`docs/api.md` in the repository.", ""]
    for module in modules:
        (docs_dir / f"{module}.md").write_text(f"# `{module}`\n\n::: {module}\n")
        depth = "  " * module.count(".")
        index.append(f"{depth}- [`{module}`]({module}.md): {summary(module)}")
    (docs_dir / "index.md").write_text("\n".join(index) + "\n")
    return {
        "site_name": "empc-cosim API reference",
        "docs_dir": str(docs_dir),
        "use_directory_urls": False,        # plain files: docs/api/cosim.master.html opens from disk
        "theme": {"name": "readthedocs"},
        "strict": True,                     # a warning (e.g. a docstring that does not parse) fails the build
        "nav": [{"Index": "index.md"}] + [{m: f"{m}.md"} for m in modules],
        "plugins": ["search", {"mkdocstrings": {"handlers": {"python": {
            "paths": [str(ROOT)], "options": HANDLER_OPTIONS}}}}],
    }


def build(out_dir: Path) -> int:
    """Render every module's page into out_dir; returns the number of modules."""
    from mkdocs.commands.build import build as mkdocs_build
    from mkdocs.config import load_config

    modules = module_names()
    with tempfile.TemporaryDirectory(prefix="empc-api-") as tmp:
        docs_dir = Path(tmp) / "docs"
        docs_dir.mkdir()
        config = write_sources(docs_dir, modules)
        config_file = Path(tmp) / "mkdocs.yml"
        config_file.write_text(json.dumps(config))      # JSON is YAML
        mkdocs_build(load_config(str(config_file), site_dir=str(out_dir.resolve())))
    return len(modules)


def main(argv: list[str] | None = None) -> int:
    """Command line: `python3 docs/build_api.py [--out DIR]`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "api",
                        help="output folder (default: docs/api/)")
    args = parser.parse_args(argv)
    n = build(args.out)
    print(f"{n} module pages in {args.out}/index.html")
    return 0


if __name__ == "__main__":
    sys.exit(main())
