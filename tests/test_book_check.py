"""The built book's checks: each kind of failure is found on a tiny page made to have it,
a good page passes, and the offline link and download checks name the page and the link."""
import json
import shutil
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import yaml

from nmsm import book, book_check, workshop
from nmsm.errors import NmsmError

ROOT = Path(__file__).resolve().parent.parent


def _mathjax_script(tmp_path):
    """The MathJax 2 of the book, configured as ``nmsm book`` configures it."""
    config = yaml.safe_load(book.generated_config(tmp_path / "_build",
                                                  ROOT / "book" / "_config.yml").read_text())
    sphinx = config["sphinx"]["config"]
    mathjax = tmp_path / "_build" / "_local_static" / sphinx["mathjax_path"].split("?")[0]
    query = sphinx["mathjax_path"].split("?")[1]
    return (f"<script>window.MathJax = {json.dumps(sphinx['mathjax2_config'])};</script>"
            f'<script src="{mathjax.as_uri()}?{query}"></script>')


GOOD_SCENE = ("<!doctype html><html><head></head><body style='margin:0'>"
              "<canvas width='200' height='100'></canvas><script>"
              "var c=document.querySelector('canvas').getContext('2d');"
              "c.fillStyle='#fff';c.fillRect(0,0,200,100);c.fillStyle='#a33';"
              "c.fillRect(40,20,120,60);</script></body></html>")
BLANK_SCENE = GOOD_SCENE.replace("c.fillStyle='#a33';c.fillRect(40,20,120,60);", "")
SOLUTION = ('<details class="admonition hide above-input"><summary>Show the solution</summary>'
            '<div class="cell_input"><pre>answer = 42</pre></div></details>')


def _page(body, head=""):
    return f"<!doctype html><html><head>{head}</head><body><article>{body}</article></body></html>"


def _scene(doc):
    import html

    return f'<iframe srcdoc="{html.escape(doc, quote=True)}" width="100%" height="200"></iframe>'


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    """Every synthetic page checked in one browser run: {page: [what failed]}. A blank
    scene or a missing MathJax is given up after 20 s (a loaded machine typesets the good
    pages well within that)."""
    tmp = tmp_path_factory.mktemp("pages")
    matplotlib.image.imsave(tmp / "figure.png", np.random.default_rng(0).random((60, 120)))
    matplotlib.image.imsave(tmp / "icon.png", np.zeros((20, 20)))
    mathjax = _mathjax_script(tmp)
    figure = '<div class="cell_output"><img src="figure.png"></div>'
    math = ('<p>a prime <span class="math notranslate nohighlight">\\(\\le h^2|f\'\'|/8\\)'
            '</span> and a fraction</p><div class="math notranslate nohighlight">'
            '\\[\\frac{a}{b}\\]</div>')
    pages = {
        "good.html": _page(math + figure + _scene(GOOD_SCENE) + SOLUTION, mathjax),
        "broken_image.html": _page(figure + '<div class="cell_output"><img src="gone.png"></div>'),
        "small_figure.html": _page('<div class="cell_output"><img src="icon.png"></div>'),
        "raw_math.html": _page("<p>the energy $$E = m c^2$$ here</p>" + figure),
        "raw_inline.html": _page(r"<p>a rate $\dot E$ in watts</p>"),
        "traceback.html": _page(
            figure + '<div class="cell_output"><div class="output traceback"><pre>'
            "Traceback (most recent call last):\n  File x\nValueError: bad</pre></div></div>"),
        "stderr_error.html": _page('<div class="cell_output"><div class="output stderr"><pre>'
                                   "RuntimeError: the solver failed</pre></div></div>"),
        "blank_canvas.html": _page(_scene(BLANK_SCENE)),
        "stuck_toggle.html": _page(SOLUTION.replace("<summary>", "<summary onclick="
                                                    "\"event.preventDefault()\">")),
        "glossary.html": _page(workshop.glossary_html(), mathjax),
        "two_scenes.html": _page(_scene(GOOD_SCENE) + math + _scene(BLANK_SCENE), mathjax),
        "math_unloaded.html": _page('<p><span class="math notranslate nohighlight">\\(x\\)'
                                    '</span></p>', '<script src="no_mathjax.js"></script>'),
    }
    for name, text in pages.items():
        (tmp / name).write_text(text)
    failures = book_check.browser_check(tmp, pages=sorted(pages), query=None, jobs=2,
                                        deadline_ms=20000, wait_seconds=180)
    found = {name: [] for name in pages}
    for f in failures:
        found[f.page].append(f.what)
    return found


def test_a_good_page_passes_every_check(checked):
    # typeset equations (primes too), a loaded figure, a drawn scene, a toggle that works
    assert checked["good.html"] == []
    # the workshop's glossary: every symbol typeset, no raw TeX
    assert checked["glossary.html"] == []


def test_scenes_are_drawn_one_at_a_time_and_each_is_named(checked):
    assert checked["two_scenes.html"] == [
        "scene 2: blank (200x100 px, 0 of 12800 sampled pixels differ from the corner, "
        "0 WebGL context(s))"]


@pytest.mark.parametrize("page, expected", [
    ("broken_image.html", "image gone.png did not load"),
    ("small_figure.html", "figure icon.png is only 20 px wide"),
    ("raw_math.html", 'raw TeX in the text: "the energy $$E = m c^2$$'),
    ("raw_inline.html", r"raw TeX in the text: "),
    ("traceback.html", "error output: Traceback (most recent call last)"),
    ("stderr_error.html", "error output: RuntimeError: the solver failed"),
    ("blank_canvas.html", "scene 1: blank (200x100 px, 0 of"),
    ("stuck_toggle.html", "'Show the solution' does not open when clicked"),
    ("math_unloaded.html", "MathJax did not typeset the equations"),
])
def test_each_failure_is_found_and_named(checked, page, expected):
    assert any(expected in what for what in checked[page]), checked[page]
    if page != "math_unloaded.html":        # one failure, nothing else reported
        assert len(checked[page]) == 1, checked[page]


def _tree(tmp_path, pages: dict):
    for name, text in pages.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path


def test_link_check_finds_missing_files_and_anchors(tmp_path):
    _tree(tmp_path, {
        "index.html": _page('<a href="notebooks/a.html#fit">fit</a> <a href="#top">top</a>'
                            '<a href="https://example.org/x#y">web</a><a href="#">none</a>'
                            '<img src="_images/f.png"><script src="_static/s.js?v=1"></script>'
                            '<span id="top"></span>'),
        "notebooks/a.html": _page('<h2 id="fit">Fit</h2><a href="../index.html#nowhere">back</a>'
                                  '<a href="b.html">gone</a><link href="../_static/%73.js">'),
        "_images/f.png": "png", "_static/s.js": "",
        "_static/template.html": '<link href="{{ pathto(x) }}">',   # a theme template
    })
    found = sorted(str(f) for f in book_check.link_check(tmp_path))
    assert found == ['notebooks/a.html: <a href="../index.html#nowhere">: no anchor #nowhere '
                     'in index.html',
                     'notebooks/a.html: <a href="b.html">: no file b.html']


def test_download_check_wants_an_existing_notebook_on_every_chapter_page(tmp_path):
    button = '<a href="../_sources/notebooks/{}.ipynb" class="btn-download-source-button">.ipynb</a>'
    _tree(tmp_path, {
        "index.html": _page("intro"),
        "notebooks/a.html": _page(button.format("a")),
        "notebooks/b.html": _page(button.format("b")),          # its file is missing
        "notebooks/c.html": _page("no button"),
        "book/page.html": _page("a markdown page: nothing to download"),
        "_sources/notebooks/a.ipynb": "{}",
    })
    found = sorted(str(f) for f in book_check.download_check(tmp_path))
    assert found == ["notebooks/b.html: its download ../_sources/notebooks/b.ipynb does not exist",
                     "notebooks/c.html: offers no .ipynb download"]


def test_the_checker_refuses_a_folder_without_a_book(tmp_path):
    with pytest.raises(NmsmError, match="no built book here"):
        book_check.check_book(tmp_path)
    assert book_check.main([str(tmp_path)]) == 1


def test_redirect_pages_are_not_checked(tmp_path):
    _tree(tmp_path, {"index.html": '<meta http-equiv="Refresh" content="0; url=book/intro.html" />',
                     "book/intro.html": _page("hello"), "_static/x.html": "x"})
    assert book_check.pages_to_check(tmp_path) == ["book/intro.html"]


def test_the_built_chapter_1_passes_every_check(tmp_path):
    """Chapter 1 executed and rendered as ``nmsm book`` does (the book's pages and chapter 1
    only), then every check of the built book: its equations (primes included) typeset,
    figures loaded, toggles working, links and anchors resolved, the notebook offered for
    download, and the search page answering."""
    shutil.copytree(ROOT / "book", tmp_path / "book",
                    ignore=shutil.ignore_patterns("_build", "_toc.yml", "chapter_times.json"))
    (tmp_path / "notebooks").mkdir()
    shutil.copy(ROOT / "notebooks" / "01_data_processing.ipynb", tmp_path / "notebooks")
    (tmp_path / "book" / "_toc.yml").write_text(
        "format: jb-book\nroot: book/intro\nchapters:\n  - file: notebooks/01_data_processing\n"
        "  - file: book/references\n")
    html_dir = book.build_book(jobs=1, root=tmp_path).parent
    lines = []
    failures = book_check.check_book(html_dir, jobs=2, query="synergy", log=lines.append)
    assert failures == []
    assert [line.split(":")[0] for line in lines] == ["book check, links",
                                                      "book check, downloads",
                                                      "book check, browser"]
    page = (html_dir / "notebooks" / "01_data_processing.html").read_text()
    assert page.count('class="math notranslate') > 20 and "<details" in page
    assert "_sources/notebooks/01_data_processing.ipynb" in page
