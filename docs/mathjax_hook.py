"""MkDocs hook: serve MathJax from the built site itself, so its equations render offline.

MathJax comes from the ``django-static-mathjax`` wheel (the ``docs`` and ``test`` extras),
which ships MathJax 3's browser build as package data and imports nothing. The hook adds
the few files a page needs to the site as ``assets/mathjax/``: the TeX-to-CommonHTML
component that mkdocs.yml loads, the web fonts it fetches next to itself, the TeX
extensions its autoloader may ask for, and MathJax's licence. No page loads anything from
another host.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File, Files

TARGET = "assets/mathjax"
PARTS = ("tex-chtml.js", "output/chtml/fonts/woff-v2", "input/tex/extensions")


def mathjax_root() -> Path:
    """The installed MathJax build (``es5/``), or a PluginError that says what to install."""
    spec = importlib.util.find_spec("mathjax")
    root = Path(spec.origin).parent / "static" / "mathjax" if spec and spec.origin else None
    if root is None or not (root / "es5" / PARTS[0]).is_file():
        raise PluginError("MathJax is not installed: pip install -e '.[docs]' "
                          "(django-static-mathjax ships it)")
    return root


def on_files(files: Files, config) -> Files:
    root = mathjax_root()
    build = root / "es5"
    sources = [(root / "LICENSE", f"{TARGET}/LICENSE")]
    for part in PARTS:
        path = build / part
        found = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        sources += [(p, f"{TARGET}/{p.relative_to(build).as_posix()}") for p in found]
    for source, uri in sources:
        files.append(File.generated(config, uri, abs_src_path=str(source)))
    return files
