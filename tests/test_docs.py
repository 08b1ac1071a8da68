"""The documentation works: the site builds with ``mkdocs build --strict``, every Python
block of README.md and docs/ runs, and every relative link and image resolves.

Python blocks run as short runs: before a page's blocks are executed, step and episode
counts given as keyword arguments (``total_steps=50_000``, ``episodes=20``, ``seeds=10``,
... see CAPS) are lowered to at most the cap, so the blocks on the page stay exactly what
a reader copies. A page's blocks run in order in one namespace (later blocks may use
earlier names), in a temporary working directory. A block preceded by a line
``<!-- not run: REASON -->`` is skipped, and REASON must be given. All the selected pages
run one after another in one subprocess (``page_results``), so JAX starts once and the
programs the pages share compile once.

The tutorial is checked as a reader follows it: its pages run in order in ONE fresh
folder, and their ``bash`` blocks run too, each ``qlearn`` command in the same process,
with its counts lowered (tests/doc_commands.py), so that no page's files collide with
another's. ``python tests/test_docs.py --full OUT.json PAGE...`` runs pages as written
(no counts lowered) and records each page's wall time: the times the tutorial quotes.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

pytestmark = pytest.mark.edge

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

# keyword -> the most a docs block may ask for when it runs here
CAPS = {"total_steps": 2_000, "steps": 2_000, "episodes": 3, "num_episodes": 40,
        "num_eval_episodes": 5, "seeds": 2, "num_seeds": 2}
_CAP_RE = re.compile(r"\b(" + "|".join(CAPS) + r")=([0-9][0-9_]*)\b")
_FENCE_RE = re.compile(r"^```(\w*)\s*$")
_NOT_RUN_RE = re.compile(r"^<!--\s*not run:\s*(\S.*?)\s*-->$")
_LINK_RE = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
TUTORIAL = ROOT / "docs" / "tutorial"
SHELL = ("bash", "sh", "shell")


def _rel(page: Path) -> str:
    return str(page.relative_to(ROOT))


def blocks(page: Path) -> list[dict]:
    """Fenced blocks of a page: language, source, first line number, skip reason."""
    found, lines = [], page.read_text().splitlines()
    i = 0
    while i < len(lines):
        match = _FENCE_RE.match(lines[i])
        if not match:
            i += 1
            continue
        previous = next((lines[j].strip() for j in range(i - 1, -1, -1) if lines[j].strip()),
                        "")
        skip = _NOT_RUN_RE.match(previous)
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
        found.append(dict(lang=match.group(1), source="\n".join(lines[i + 1:end]),
                          line=i + 1, skip=skip.group(1) if skip else None))
        i = end + 1
    return found


def shorten(source: str) -> str:
    """Lower every capped keyword's count to at most its cap."""
    def cap(match):
        value = int(match.group(2).replace("_", ""))
        return f"{match.group(1)}={min(value, CAPS[match.group(1)])}"

    return _CAP_RE.sub(cap, source)


def _runs(page: Path, block: dict) -> bool:
    """Whether the docs test runs this block: Python anywhere, shell on tutorial pages."""
    return not block["skip"] and (block["lang"] == "python" or
                                  (block["lang"] in SHELL and page.parent == TUTORIAL))


def _python_pages():
    return [p for p in PAGES if any(_runs(p, b) for b in blocks(p))]


def test_shorten_and_not_run_markers():
    assert shorten("train(total_steps=50_000, seeds=10, eval_period=2_000)") == \
        "train(total_steps=2000, seeds=2, eval_period=2_000)"
    assert shorten("evaluate(run, episodes=2)") == "evaluate(run, episodes=2)"
    # every "not run" marker gives a reason and stands right before a block
    for page in PAGES:
        lines = page.read_text().splitlines()
        for k, line in enumerate(lines):
            if line.strip().startswith("<!-- not run"):
                assert _NOT_RUN_RE.match(line.strip()), f"{_rel(page)}:{k + 1}: no reason"
                following = next(l for l in lines[k + 1:] if l.strip())
                assert following.startswith("```"), f"{_rel(page)}:{k + 1}: not before a block"


# XLA's compile time, not the 2k-step runs, is most of the blocks' cost: the runner
# compiles without LLVM's optimisations (about half the CPU time of a page, measured).
FAST_COMPILE = "--xla_backend_optimization_level=0"


def run_pages(pages: list[Path], full: bool = False) -> dict[str, dict]:
    """Run each page's blocks as described above, in this process, page after page (the
    tutorial's pages in one shared folder). Returns page -> {"failure": None if its
    blocks ran, else the failing block's traceback; "wall_s": the page's seconds}.
    ``full``: counts as the page gives them."""
    import contextlib
    import io
    import tempfile
    import time
    import traceback

    import doc_commands

    results, tutorial_folder = {}, None
    for page in pages:
        if page.parent == TUTORIAL:
            tutorial_folder = tutorial_folder or tempfile.mkdtemp(prefix="qlearn-tutorial-")
            os.chdir(tutorial_folder)
        else:
            os.chdir(tempfile.mkdtemp(prefix="qlearn-docs-"))
        # a real module, so that dataclasses defined in a block can find their module
        module = types.ModuleType("qlearn_docs_page")
        sys.modules[module.__name__] = module
        results[_rel(page)] = result = {"failure": None}
        start = time.perf_counter()
        for block in blocks(page):
            if not _runs(page, block):
                continue
            name = f"{_rel(page)}:{block['line']}"
            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    if block["lang"] in SHELL:
                        for argv in doc_commands.commands(block["source"]):
                            doc_commands.run(argv, shorten_counts=not full)
                    else:
                        source = block["source"] if full else shorten(block["source"])
                        exec(compile(source, name, "exec"), module.__dict__)  # noqa: S102
            except BaseException:  # noqa: BLE001 - reported by the page's test
                result["failure"] = f"{name}:\n{traceback.format_exc()[-4000:]}"
                break
        result["wall_s"] = round(time.perf_counter() - start, 1)
    return results


@pytest.fixture(scope="session")
def page_results(request, tmp_path_factory):
    """Every selected page's blocks, run in ONE subprocess (one JAX start-up, one
    in-memory compile cache, the session's persistent one, FAST_COMPILE); then, when
    test_every_tutorial_figure_still_draws is selected, every tutorial figure at a tiny
    size in the same process (under "figures": its folder and failure)."""
    import json

    names = {item.originalname for item in request.session.items}
    wanted = [item.callspec.params["page"] for item in request.session.items
              if item.originalname == "test_python_blocks_run"]
    folder = tmp_path_factory.mktemp("docs")
    out = folder / "results.json"
    figures = (["--figures", str(folder / "figures")]
               if "test_every_tutorial_figure_still_draws" in names else [])
    flags = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()
    # Every page runs in this one process, which takes tens of minutes on a loaded 2-core
    # machine: the limit is there to catch a hang, not to fail a slow machine.
    done = subprocess.run([sys.executable, __file__, *figures, str(out), *map(str, wanted)],
                          cwd=ROOT, capture_output=True, text=True, timeout=3600,
                          env={**os.environ, "XLA_FLAGS": flags})
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.parametrize("page", _python_pages(), ids=_rel)
def test_python_blocks_run(page, page_results):
    failure = page_results[_rel(page)]["failure"]
    assert failure is None, failure


@pytest.mark.slow
def test_every_tutorial_figure_still_draws(page_results):
    """docs/make_figures.py draws every figure of docs/figures/tutorial/ from the current
    code: each figure's function runs at a tiny size (``make_figures.py --tiny``: the docs
    blocks' caps, in page_results' process, so that the programs compiled for the
    tutorial's snippets serve it too) into a temporary folder, and writes exactly the
    files the tutorial shows. CI does not redraw the committed figures."""
    figures = page_results["figures"]
    assert figures["failure"] is None, figures["failure"]
    drawn = sorted(p.name for p in (Path(figures["folder"]) / "tutorial").glob("*.png"))
    shown = sorted(p.name for p in (ROOT / "docs" / "figures" / "tutorial").glob("*.png"))
    assert drawn == shown


def _links(page: Path):
    text = page.read_text()
    # not inside fenced blocks or inline code
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    text = re.sub(r"`[^`\n]*`", "", text)
    for target in _LINK_RE.findall(text):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        yield target


# a figure a page quotes: a decimal, a count with thousands separators, a percentage
_QUOTED_RE = re.compile(r"(?<![\w.,])(\d{1,3}(?:,\d{3})+|\d+\.\d+|\d+(?=%|-\d+%))"
                        r"(?![\w]|\.\d)")
# references, not figures: "Example 6.7", "Figure 4", "v5"
_CITED_RE = re.compile(r"\b(Example|Figure|Section|Table|Chapter|v)\s?\d+(\.\d+)*", re.I)


def _digits(text: str) -> str:
    return re.sub(r"(?<=\d)[_,](?=\d)", "", text)


def unsourced_figures(page: Path) -> list[str]:
    """The figures a page's prose quotes that no block of the page shows: every number
    must be in a command, a snippet, an output block or inline code of the same page
    (the page's time line aside: ``test_docs.py --full`` measures it)."""
    text = page.read_text()
    prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    inline = re.findall(r"`([^`\n]*)`", prose)
    shown = _digits(" ".join([b["source"] for b in blocks(page)] + inline))
    have = set(re.findall(r"\d+(?:\.\d+)?", shown))
    prose = "\n".join(line for line in re.sub(r"`[^`\n]*`", "", prose).splitlines()
                      if not line.startswith("*Time on a laptop CPU"))
    prose = re.sub(r"\]\([^)]*\)", "]", _CITED_RE.sub("", prose))
    return [n for n in _QUOTED_RE.findall(prose) if _digits(n) not in have]


def test_quoted_figures_pattern(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("*Time on a laptop CPU: about 1.5 min.*\n\n```python\nrun(steps=2_000)\n"
                    "```\n\n```text\nreturn 13.6\n```\n\nIt reached 13.6 in 2,000 steps "
                    "(`gamma=0.99`, 0.99; Example 6.7), 61.5 ms an update, 35-50% more.\n")
    assert unsourced_figures(page) == ["61.5", "35", "50"]


@pytest.mark.parametrize("page", sorted(TUTORIAL.glob("*.md")), ids=_rel)
def test_every_figure_a_tutorial_page_quotes_comes_from_the_page(page):
    """Every number a tutorial page quotes is shown by a command or snippet of that
    page (its printed output included), so that a reader can reproduce it there."""
    assert unsourced_figures(page) == []


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_relative_links_resolve(page):
    missing = []
    for target in _links(page):
        path = target.split("#", 1)[0]
        if not (page.parent / path).exists():
            missing.append(target)
    assert not missing, f"{_rel(page)}: links to missing files: {missing}"


def test_readme_is_short_and_keeps_the_quick_start():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    tests = ("python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && "
             ".venv/bin/python -m pytest -n auto --dist loadscope\n")
    assert ("python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/qlearn train\n"
            + tests) in text
    assert tests in (ROOT / ".ci" / "run").read_text()  # CI runs the README's command


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built once with ``mkdocs build --strict`` (skipped without the docs
    extra); the build's failure is the first test's."""
    missing = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers",
                           "mathjax")
               if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"docs tools not installed ({', '.join(missing)}): "
                    "pip install -e '.[docs]'")
    site = tmp_path_factory.mktemp("site")
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(site)], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
                          timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    return site


def test_mkdocs_build_strict(site):
    assert (site / "index.html").exists()
    assert (site / "reference" / "api" / "index.html").exists()
    # offline: no page asks for web fonts or a CDN
    for html in site.rglob("*.html"):
        text = html.read_text()
        for host in ("fonts.googleapis.com", "fonts.gstatic.com", "cdn.jsdelivr.net",
                     "unpkg.com", "cdnjs.cloudflare.com"):
            assert host not in text, f"{html.relative_to(site)} loads from {host}"


_MATH_RE = re.compile(r'<(span|div) class="arithmatex">(.*?)</\1>', re.S)


def _equations(site: Path) -> list[list]:
    """[page, tex, display] of every equation arithmatex marked in the built site."""
    import html

    found = []
    for page in sorted(site.rglob("*.html")):
        for match in _MATH_RE.finditer(page.read_text()):
            tex = html.unescape(match.group(2)).strip()
            found.append([str(page.relative_to(site)), tex[2:-2], tex.startswith("\\[")])
    return found


def test_equations_render_offline(site):
    """The tutorial's maths is LaTeX that the site's own MathJax typesets: the pages load
    MathJax from assets/mathjax/, the fonts it asks for are there, and every equation
    parses with no unknown macro (checked with that MathJax under Node, where Node is)."""
    import json
    import shutil

    tutorial = (site / "tutorial" / "02-dynamic-programming" / "index.html").read_text()
    assert 'src="../../assets/mathjax/tex-chtml.js"' in tutorial
    assert "Q^*(s, a) = R(s, a)" in tutorial  # the Bellman optimality equation for Q*
    mathjax = site / "assets" / "mathjax"
    assert (mathjax / "tex-chtml.js").is_file() and (mathjax / "LICENSE").is_file()
    assert list((mathjax / "output" / "chtml" / "fonts" / "woff-v2").glob("*.woff"))
    equations = _equations(site)
    assert len(equations) >= 40
    assert {Path(page).parts[0] for page, _, _ in equations} >= {"tutorial"}
    node = shutil.which("node")
    if node is None:
        pytest.skip("node not installed: the equations' TeX is not parsed")
    es5 = Path(importlib.util.find_spec("mathjax").origin).parent / "static" / "mathjax" / "es5"
    done = subprocess.run([node, str(ROOT / "tests" / "mathjax_check.js"), str(es5)],
                          input=json.dumps(equations), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]


def draw_figures(folder: Path) -> dict:
    """docs/make_figures.py --tiny --out FOLDER, in this process: {"folder", "failure"}."""
    import contextlib
    import io
    import traceback

    spec = importlib.util.spec_from_file_location("make_figures",
                                                  ROOT / "docs" / "make_figures.py")
    try:
        make_figures = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(make_figures)
        with contextlib.redirect_stdout(io.StringIO()):
            make_figures.main(["--tiny", "--out", str(folder)])
    except BaseException:  # noqa: BLE001 - reported by the figures' test
        return {"folder": str(folder), "failure": traceback.format_exc()[-4000:]}
    return {"folder": str(folder), "failure": None}


if __name__ == "__main__":   # page_results: [--full] [--figures DIR] results.json page...
    import argparse
    import json

    from qlearn.api import enable_compilation_cache

    parser = argparse.ArgumentParser()
    parser.add_argument("--full", action="store_true", help="the pages' own counts")
    parser.add_argument("--figures", type=Path, help="also draw the figures, tiny, here")
    parser.add_argument("results", type=Path)
    parser.add_argument("pages", nargs="*", type=Path)
    args = parser.parse_args()
    target = args.results.resolve()  # the pages change the working directory
    enable_compilation_cache()  # $QLEARN_CACHE_DIR: the test session's
    found = run_pages([p.resolve() for p in args.pages], full=args.full)
    if args.figures is not None:
        found["figures"] = draw_figures(args.figures.resolve())
    target.write_text(json.dumps(found, indent=1))
