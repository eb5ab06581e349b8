"""Sphinx configuration of needle_py's documentation (built by `.ci/run` with warnings as errors)."""

from __future__ import annotations

import logging
import os

import needle_py

project = "needle_py"
author = "needle_py contributors"
copyright = "needle_py contributors, MIT licence"
release = needle_py.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "examples", "Thumbs.db", ".DS_Store"]
myst_enable_extensions = ["dollarmath", "amsmath", "deflist"]
myst_heading_anchors = 3

html_theme = "furo"
html_title = f"needle_py {release}"
html_static_path = ["_static"]

# The API reference: one page per stage listing every public name of its __all__ (docs/api.md); the
# pages are written at build time into docs/api/ (not committed).
autosummary_generate = False
autodoc_default_options = {"members": True, "inherited-members": False, "show-inheritance": False}
autodoc_typehints = "none"
numpydoc_show_class_members = False
numpydoc_validation_checks: set[str] = set()
numpydoc_xref_param_type = False
# A dataclass's fields appear as attributes: numpydoc reads them from the docstring's sections.
numpydoc_attributes_as_param_list = False

# MathJax: the default (version 3 from its CDN), or a local MathJax 2 when NEEDLE_DOCS_MATHJAX names
# its MathJax.js, e.g. Debian's libjs-mathjax for an offline look at the pages:
# NEEDLE_DOCS_MATHJAX="file:///usr/share/javascript/mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML"
# (view with `chromium --allow-file-access-from-files`).
if os.environ.get("NEEDLE_DOCS_MATHJAX"):
    mathjax_path = os.environ["NEEDLE_DOCS_MATHJAX"]
    myst_update_mathjax = False
    mathjax2_config = {
        "tex2jax": {"processClass": "math|output_area", "ignoreClass": "tex2jax_ignore|mathjax_ignore"}
    }

# The gallery runs in this process: keep the FEM library's and Dask's INFO logging out of its output
# and the build's log (Dask reads its level from the environment when it is first imported).
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")
for _name in ("skfem", "distributed"):
    logging.getLogger(_name).setLevel(logging.WARNING)

sphinx_gallery_conf = {
    "examples_dirs": "examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_",
    "within_subsection_order": "FileNameSortKey",
    "download_all_examples": False,
    "remove_config_comments": True,
    "matplotlib_animations": False,
}

nitpicky = False


# --- The API reference's pages, written from each stage's __all__ before Sphinx reads the sources ---

STAGES = [
    "needle_py.contract",
    "needle_py.tissue",
    "needle_py.planning",
    "needle_py.estimation",
    "needle_py.systems",
    "needle_py.validation",
    "needle_py.certification",
    "needle_py.refinement",
    "needle_py.pipeline",
    "needle_py.output",
    "needle_py.apps.experiments",
    "needle_py.apps.cli",
]


def _public_names(module_name: str) -> list[str]:
    import importlib
    import inspect

    module = importlib.import_module(module_name)
    names = getattr(module, "__all__", None)
    if names is None:  # a module without __all__: what it defines itself, without an underscore
        names = [
            n
            for n, obj in vars(module).items()
            if not n.startswith("_")
            and (inspect.isclass(obj) or inspect.isfunction(obj))
            and getattr(obj, "__module__", None) == module_name
        ]
    return sorted(names)


def _constant_home(module_name: str, name: str) -> str:
    """The submodule that documents constant ``name`` with a ``#:`` comment (else ``module_name``)."""
    import importlib
    import pkgutil

    from sphinx.pycode import ModuleAnalyzer

    module = importlib.import_module(module_name)
    homes = [module_name]
    if hasattr(module, "__path__"):
        homes += [info.name for info in pkgutil.iter_modules(module.__path__, module_name + ".")]
    for home in homes:
        try:
            if ("", name) in ModuleAnalyzer.for_module(home).find_attr_docs():
                return home
        except Exception:  # no source to read
            continue
    return module_name


def _is_constant(module_name: str, name: str) -> bool:
    import importlib
    import inspect

    obj = getattr(importlib.import_module(module_name), name)
    return not (inspect.isclass(obj) or callable(obj))


def _directive(module_name: str, name: str) -> str:
    import importlib
    import inspect

    obj = getattr(importlib.import_module(module_name), name)
    if inspect.isclass(obj):
        return f".. autoclass:: {name}\n   :members:\n"
    if callable(obj):
        return f".. autofunction:: {name}\n"
    return f".. autodata:: {_constant_home(module_name, name)}.{name}\n"


def _write_api_pages() -> None:
    """One page per stage: its docstring, a summary table of its public names, then each name."""
    from pathlib import Path

    root = Path(__file__).parent / "api"
    root.mkdir(exist_ok=True)
    for name in STAGES:
        names = _public_names(name)
        lines = [name, "=" * len(name), "", f".. automodule:: {name}", "   :no-members:", ""]
        lines += [f".. currentmodule:: {name}", "", ".. autosummary::", ""]
        lines += [f"   {n}" for n in names if not _is_constant(name, n)] + [""]
        constants = [n for n in names if _is_constant(name, n)]
        lines += [_directive(name, n) for n in names if n not in constants]
        if constants:
            lines += ["Constants", "---------", ""] + [_directive(name, n) for n in constants]
        text = "\n".join(lines) + "\n"
        page = root / f"{name}.rst"
        if not page.exists() or page.read_text() != text:
            page.write_text(text)


_write_api_pages()
