"""Sphinx configuration of the sb3_batchirl documentation.

Build from the repository root (offline: no intersphinx, nothing fetched):
``python -m sphinx -W --keep-going -b html docs docs/_build/html``.
The results pages under ``docs/results/`` are regenerated from ``benchmarks/results/`` first (``gen_results.py``).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
# Document the checkout being built, not whichever copy of the package happens to be installed.
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(DOCS))

import gen_results  # noqa: E402

import sb3_batchirl  # noqa: E402

gen_results.write_pages()

project = "sb3_batchirl"
author = "sb3_batchirl contributors"
copyright = "2026, sb3_batchirl contributors"
release = sb3_batchirl.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "results_text", "Thumbs.db", ".DS_Store"]
myst_heading_anchors = 3

# autodoc: the :param: docstrings are SB3's convention; signatures carry the types.
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autoclass_content = "both"
# Optional extras (the ICU-Sepsis asset, rl_zoo3, minari, ray) are imported lazily; nothing needs mocking.

html_theme = "furo"
html_title = f"sb3_batchirl {release}"
html_static_path = ["_static"]
html_css_files = ["tables.css"]

# Docstrings write array shapes as numpy does, ``(B, *obs_shape)``; outside a literal, reST would read that ``*``
# as the start of an emphasis. Escape a ``*`` before a ``...shape`` name, outside ``literal`` spans, before parsing.
_LITERAL = re.compile(r"(``.*?``)")
_STAR_NAME = re.compile(r"(?<![\\*\w])\*(?=\w*shape\b)")


def _escape_shape_stars(app: object, what: str, name: str, obj: object, options: object, lines: list[str]) -> None:
    for i, line in enumerate(lines):
        parts = _LITERAL.split(line)
        lines[i] = "".join(p if p.startswith("``") else _STAR_NAME.sub(r"\\*", p) for p in parts)


def setup(app: Any) -> None:
    app.connect("autodoc-process-docstring", _escape_shape_stars)
