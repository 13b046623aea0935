"""Sphinx configuration of the ilcrun docs: MyST Markdown, the furo theme, the CLI reference from the Typer app
(sphinxcontrib-typer), the config reference from the pydantic models (autodoc_pydantic) and the HDF5 dataset
table from ``ilcrun.results.names``. Builds offline: ``sphinx-build -W -b html docs docs/_build/html``."""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(DOCS / "_ext"))  # benchtables: the benchmarks page from benchmarks/results/*.json

import ilcrun  # noqa: E402

project = "ilcrun"
author = "the ilcrun authors"
copyright = "the ilcrun authors"
release = version = ilcrun.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinxcontrib.typer",
    "sphinxcontrib.autodoc_pydantic",
    "benchtables",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
exclude_patterns = ["_build", "_ext", "figures/make_figures.sh"]
html_theme = "furo"
html_title = f"ilcrun {release}"
html_static_path: list[str] = []
# offline: no intersphinx, no remote images; mathjax is loaded by the reader's browser, not by the build
intersphinx_mapping: dict = {}
nitpicky = False
suppress_warnings = ["myst.xref_missing"]

autodoc_member_order = "bysource"
autodoc_typehints = "none"
autodoc_default_options = {"members": True, "show-inheritance": False}
autodoc_pydantic_model_show_json = False
autodoc_pydantic_model_show_config_summary = False
autodoc_pydantic_model_show_validator_summary = False
autodoc_pydantic_model_show_validator_members = False
autodoc_pydantic_model_show_field_summary = True
autodoc_pydantic_field_list_validators = False
autodoc_pydantic_model_member_order = "bysource"
autodoc_pydantic_model_undoc_members = True
autodoc_pydantic_model_show_field_summary = True
autodoc_pydantic_field_show_constraints = False
autodoc_pydantic_model_signature_prefix = "section"
autodoc_pydantic_field_signature_prefix = "field"


def _hdf5_tables() -> str:
    """The dataset table of run and sweep files, from ``ilcrun.results.names.DATASETS`` (units, axes, description)."""
    from ilcrun.results import names

    rows = ["| group kind | dataset | units | axes | description |", "|---|---|---|---|---|"]
    for (kind, name), (units, dims, desc) in names.DATASETS.items():
        esc = lambda s: str(s).replace("|", "\\|")  # noqa: E731
        rows.append(f"| {kind} | `{name}` | `{esc(units)}` | {', '.join(dims) or '-'} | {esc(desc)} |")
    groups = ["| group | kind |", "|---|---|"] + [f"| `/{g}` | {k} |" for g, k in names.GROUP_KIND.items()]
    return ("Generated from `ilcrun.results.names` when the docs are built.\n\n" + "\n".join(rows)
            + "\n\nWhich groups hold which kind of dataset:\n\n" + "\n".join(groups) + "\n")


def _write_generated(app) -> None:  # noqa: ANN001
    out = DOCS / "reference" / "_generated"
    out.mkdir(exist_ok=True)
    target = out / "hdf5_datasets.md"
    text = _hdf5_tables()
    if not target.exists() or target.read_text() != text:
        target.write_text(text)


def _plain_field_text(app, what, name, obj, options, lines) -> None:  # noqa: ANN001
    """The config models' field descriptions are plain text in which ``|u_i|`` means an absolute value, not a
    reStructuredText substitution: escape the bars so that a description is shown as written."""
    if not name.startswith("ilcrun.config."):
        return
    for i, line in enumerate(lines):
        lines[i] = _bars(line)


def _bars(text: str) -> str:
    return text.replace("|", "\\|")


def _escape_field_descriptions() -> None:
    """autodoc_pydantic adds a field's ``description`` without the docstring event: escape it the same way."""
    from sphinxcontrib.autodoc_pydantic.directives.autodocumenters import PydanticFieldDocumenter

    original = PydanticFieldDocumenter._get_field_description
    if getattr(original, "_ilcrun_escaped", False):
        return

    def escaped(self):  # noqa: ANN001, ANN202
        d = original(self)
        return _bars(d) if isinstance(d, str) else d

    escaped._ilcrun_escaped = True  # type: ignore[attr-defined]
    PydanticFieldDocumenter._get_field_description = escaped


def setup(app):  # noqa: ANN001, ANN201
    app.connect("builder-inited", _write_generated)
    app.connect("autodoc-process-docstring", _plain_field_text)
    _escape_field_descriptions()
    return {"parallel_read_safe": True}
