"""The book's text: no development traces, every glued number glued by its own chapter,
and in an executed chapter every glued value on the rendered page.

A number quoted in a chapter's prose that a computation produced is inserted from the
executed cell with myst-nb's ``glue`` (``{glue:text}`ch3_name:.1f```), so the text cannot
disagree with the output on another machine. These tests check the text statically (all
chapters, no execution) and one cheap chapter end to end (executed and rendered by
``nmsm.book``, the same path as ``nmsm book``).
"""
import ast
import html
import json
import re
import shutil
from pathlib import Path

import pytest

from nmsm import book

ROOT = Path(__file__).resolve().parent.parent
#: the chapters NN_*.ipynb and their advanced pages NNa_*.ipynb (chapter "NA", glue names chNa_)
CHAPTERS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb")) + \
    sorted((ROOT / "notebooks").glob("[0-9][0-9][a-z]_*.ipynb"))
PAGES = sorted((ROOT / "book").glob("*.md"))
#: the book's other notebook pages (the workshop, the speed page)
NOTEBOOK_PAGES = sorted(set((ROOT / "book").glob("*.ipynb")) | set((ROOT / "notebooks").glob("*.ipynb"))
                        - set(CHAPTERS))

#: development traces: how the text was written, goals of the project, dates of
#: measurement, files a book reader cannot see (case-insensitive regular expressions)
TRACES = {
    "'issue'": r"\bissues?\b",
    "a target of the project": r"target \(issue\)|targets? of (this|the) (project|chapter)"
                               r"|the target of this chapter|acceptance target",
    "the earlier version": r"the earlier version of this chapter",
    "recalled, not read": r"recalled, not read",
    "text extraction": r"lost in the text extraction",
    "the text we work from": r"the text we work from",
    "a date of measurement": r"measured (on )?20\d\d|\b20\d\d-\d\d-\d\d\b",
    "when the chapter was written": r"when (the|this) chapter was written",
    "NOTES.md": r"notes\.md",
    "a path outside the book": r"(?<![\w.])(shared|bench|tests)/",
    "a source file path": r"\bnmsm/[\w/]*\.py\b",
    "TODO": r"\btodo\b",
}


def _chapter_number(path):
    """(number, letter) of a chapter file: 08_x -> (8, ""), 08a_x -> (8, "a")."""
    m = re.match(r"(\d\d)([a-z]?)_", path.name)
    return int(m.group(1)), m.group(2)


def _cells(path):
    return json.loads(path.read_text())["cells"]


def _markdown(path):
    """(cell index, text) of every markdown cell of a notebook, or the page itself."""
    if path.suffix == ".md":
        return [(0, path.read_text())]
    return [(i, "".join(c["source"])) for i, c in enumerate(_cells(path))
            if c["cell_type"] == "markdown"]


def trace_findings(texts):
    """``[(where, what, excerpt)]`` for every development trace in ``[(where, text)]``."""
    found = []
    for where, text in texts:
        for what, pattern in TRACES.items():
            for m in re.finditer(pattern, text, flags=re.IGNORECASE):
                excerpt = text[max(0, m.start() - 40):m.end() + 40].replace("\n", " ")
                found.append((where, what, excerpt))
    return found


def test_the_trace_scan_finds_each_kind_of_trace():
    texts = [("a", "Target (issue): RMS below 1 mm"), ("b", "measured 2026-12-13 on this"),
             ("c", "see `bench/mtp.py` and tests/test_mtp.py"), ("d", "in shared/NOTES.md"),
             ("e", "the targets of this project"), ("f", "nmsm/mtp.py does it"),
             ("g", "the reference's tissue and its targets within the tracked range")]
    found = {(w, what) for w, what, _ in trace_findings(texts)}
    assert ("a", "'issue'") in found and ("a", "a target of the project") in found
    assert ("b", "a date of measurement") in found
    assert {("c", "a path outside the book"), ("d", "NOTES.md"),
            ("d", "a path outside the book"), ("e", "a target of the project"),
            ("f", "a source file path")} <= found
    assert not [w for w, _ in found if w == "g"]     # "tissue", a tracking target: fine


@pytest.mark.parametrize("path", CHAPTERS + PAGES + NOTEBOOK_PAGES, ids=lambda p: p.stem)
def test_no_development_traces_in_the_text(path):
    found = trace_findings([(f"cell {i}", t) for i, t in _markdown(path)])
    assert not found, f"{path.name}: " + "; ".join(f"{w}: {what} in '...{e}...'"
                                                  for w, what, e in found)


# ---------------------------------------------------------------------- glue, statically
GLUE_ROLE = re.compile(r"\{glue(?::(?:text|md|any|math|figure))?\}`([^`]+)`")
GLUE_DIRECTIVE = re.compile(r"^\s*(?:```+|:::+)\{glue(?::\w+)?\}\s+(\S+)", re.MULTILINE)


def glue_uses(markdown: str) -> list[tuple[str, str]]:
    """``[(name, format spec)]`` of every glue role and directive in a markdown text."""
    uses = []
    for m in GLUE_ROLE.finditer(markdown):
        content = m.group(0)
        key, _, spec = m.group(1).partition(":") if content.startswith("{glue:text}") \
            else (m.group(1), "", "")
        uses.append((key, spec))
    uses += [(m.group(1), "") for m in GLUE_DIRECTIVE.finditer(markdown)]
    return uses


def glued_names(code: str) -> list[str]:
    """Regular expressions of the names ``glue(name, ...)`` gives in a chapter's code
    (an f-string name becomes a pattern, its fields matching any text)."""
    tree = ast.parse("\n".join(line for line in code.splitlines()
                               if not line.lstrip().startswith(("%", "!"))))
    names = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and node.args):
            continue
        f = node.func
        if not ((isinstance(f, ast.Name) and f.id == "glue")
                or (isinstance(f, ast.Attribute) and f.attr == "glue")):
            continue
        arg = node.args[0]
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
            names.append(re.escape(arg.value))
        elif isinstance(arg, ast.JoinedStr):
            names.append("".join(re.escape(v.value) if isinstance(v, ast.Constant) else ".+"
                                 for v in arg.values))
        elif isinstance(arg, ast.Name):
            # glue(name, text) in a loop over a dict keyed by glue names: the dict's keys
            names += [re.escape(k.value) for d in ast.walk(tree) if isinstance(d, ast.Dict)
                      for k in d.keys if isinstance(k, ast.Constant)
                      and isinstance(k.value, str) and re.match(r"ch\d+_", k.value)]
    return names


def _code(path):
    return "\n".join("".join(c["source"]) for c in _cells(path) if c["cell_type"] == "code")


def test_glue_uses_and_names_are_read_as_myst_nb_reads_them():
    md = ("RMSE {glue:text}`ch3_rmse_knee:.1f` N m, {glue:text}`ch3_muscle` and {glue}`ch3_x`\n"
          "```{glue:figure} ch3_fig\n```\n")
    assert glue_uses(md) == [("ch3_rmse_knee", ".1f"), ("ch3_muscle", ""), ("ch3_x", ""),
                             ("ch3_fig", "")]
    code = ("from myst_nb import glue\nglue('ch3_a', 1.0, display=False)\n"
            "for c in cs:\n    glue(f'ch3_rmse_{c}', 2.0, display=False)\n%matplotlib inline\n")
    patterns = glued_names(code)
    looped = glued_names("rows = {'ch3_row_a': 'x', 'other': 1}\nfor k, v in rows.items():\n"
                         "    glue(k, v, display=False)\n")
    assert any(re.fullmatch(p, "ch3_row_a") for p in looped)
    assert not any(re.fullmatch(p, "other") for p in looped)
    assert any(re.fullmatch(p, "ch3_rmse_knee") for p in patterns)
    assert any(re.fullmatch(p, "ch3_a") for p in patterns)
    assert not any(re.fullmatch(p, "ch3_b") for p in patterns)


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.stem)
def test_every_glued_name_in_the_text_is_glued_by_the_same_chapter(path):
    used = [name for _, text in _markdown(path) for name, _ in glue_uses(text)]
    patterns = glued_names(_code(path))
    missing = sorted({n for n in used if not any(re.fullmatch(p, n) for p in patterns)})
    assert not missing, f"{path.name}: glued in the text but by no code cell: {missing}"
    number, letter = _chapter_number(path)
    foreign = sorted({n for n in used if not n.startswith(f"ch{number}{letter}_")})
    assert not foreign, f"{path.name}: glue names must start with ch{number}{letter}_: {foreign}"


# ------------------------------------------------------------- glue, executed and rendered
#: the chapter executed end to end: pure signal processing, about 15-20 s on one core
EXECUTED_CHAPTER = "01_data_processing"


def _page_text(page: Path) -> str:
    body = re.sub(r"<script.*?</script>|<style.*?</style>", " ", page.read_text(), flags=re.S)
    return re.sub(r"\s+", " ", html.unescape(re.sub(r"<[^>]+>", "", body)))


def _glued_values(notebook: Path) -> dict:
    """``{name: text/plain}`` of every value a cell of the executed notebook glued."""
    values = {}
    for cell in _cells(notebook):
        for out in cell.get("outputs", []):
            meta = out.get("metadata", {}).get("scrapbook")
            if meta:
                data = out["data"]
                values[meta["name"]] = data.get(meta["mime_prefix"] + "text/plain",
                                                data.get("text/plain"))
    return values


def test_an_executed_chapter_shows_every_glued_value_on_its_page(tmp_path):
    from myst_nb.core.variables import format_plain_text

    source = ROOT / "notebooks" / f"{EXECUTED_CHAPTER}.ipynb"
    uses = [u for _, text in _markdown(source) for u in glue_uses(text)]
    assert len(uses) >= 5, "the executed chapter should quote its numbers through glue"
    shutil.copytree(ROOT / "book", tmp_path / "book",
                    ignore=shutil.ignore_patterns("_build", "_toc.yml", "chapter_times.json"))
    (tmp_path / "notebooks").mkdir()
    shutil.copy(source, tmp_path / "notebooks")
    extra = "  - file: book/references\n" if (ROOT / "book" / "references.md").is_file() else ""
    (tmp_path / "book" / "_toc.yml").write_text(
        f"format: jb-book\nroot: book/intro\nchapters:\n  - file: notebooks/{EXECUTED_CHAPTER}\n"
        + extra)
    book.build_book(jobs=1, root=tmp_path)   # -W: an unknown glue name fails the build
    executed = tmp_path / "book" / "_build" / "_executed" / "notebooks" / source.name
    values = _glued_values(executed)
    html_file = tmp_path / "book" / "_build" / "html" / "notebooks" / f"{EXECUTED_CHAPTER}.html"
    page = _page_text(html_file)
    # clean outputs: the phase's log lines are part of the cell's output, no stderr box,
    # no solver banner
    assert 'class="output stderr' not in html_file.read_text()
    assert "nmsm.preprocess:" in page
    assert not re.search(r"This program contains Ipopt|Online Active Set Strategy", page)
    for name, spec in uses:
        assert name in values, f"{name} was not glued when the chapter ran"
        shown = format_plain_text(values[name], spec or "s")
        assert not shown.startswith(("np.", "array(")), \
            f"{name}: glue a Python number or string, not {values[name]!r}"
        assert shown in page, f"{name}: '{shown}' is not on the rendered page"
    assert "{glue" not in page


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.stem)
def test_each_chapter_title_carries_its_number(path):
    """The table of contents shows the chapters' own titles: "# N. Title" for NN_*.ipynb,
    "# NA. Title" for an advanced page NNa_*.ipynb."""
    title = _markdown(path)[0][1].splitlines()[0]
    number, letter = _chapter_number(path)
    label = f"{number}{letter.upper()}"
    assert re.match(rf"# {label}\. \S", title), f"{path.name}: title '{title}' lacks '{label}. '"


# ------------------------------------------------------------------ the glue helper
def test_glue_records_plain_python_values_that_myst_nb_can_format(monkeypatch):
    import myst_nb
    import numpy as np
    from myst_nb.core.variables import format_plain_text

    from nmsm.errors import DataError

    recorded = []
    monkeypatch.setattr(myst_nb, "glue", lambda name, value, display=True:
                        recorded.append((name, value, display)))
    book.glue("ch8_a", np.float64(1.25))
    book.glue("ch8_b", np.array([3]))
    book.glue("ch8_c", np.int64(7), display=True)
    book.glue("ch8_d", "SO-Gen 3.1, SO-Cal 2.9")
    book.glue("ch8_e", np.bool_(True))
    assert recorded == [("ch8_a", 1.25, False), ("ch8_b", 3, False), ("ch8_c", 7, True),
                        ("ch8_d", "SO-Gen 3.1, SO-Cal 2.9", False), ("ch8_e", True, False)]
    assert [type(v) for _, v, _ in recorded] == [float, int, int, str, bool]
    # what the page shows: the plain value formats, a NumPy scalar's repr would not
    assert format_plain_text(repr(recorded[0][1]), ".1f") == "1.2"
    with pytest.raises(ValueError):
        format_plain_text(repr(np.float64(1.25)), ".1f")
    with pytest.raises(DataError, match=r"glue 'ch8_f'.*shape \(2,\)"):
        book.glue("ch8_f", np.array([1.0, 2.0]))
    assert len(recorded) == 5
