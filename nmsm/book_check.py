"""Check the built book as a learner's browser shows it, and its internal links.

    python -m nmsm.book_check [HTML_DIR] [--jobs N] [--query WORD] [--no-browser]

(``HTML_DIR`` defaults to ``book/_build/html``.) Two kinds of checks, each failure naming
the page and what failed:

- **in a browser** (:func:`browser_check`): every page is opened by headless Chromium
  (:class:`Browser`, driven over the DevTools protocol) from a copy of the HTML tree into
  which a checking script is injected; once the page has loaded and MathJax has typeset
  it (or :data:`PAGE_DEADLINE_MS` has passed), the script loads the embedded 3D scenes
  one at a time and then writes its verdict as JSON into the page, which is read back. It
  asserts: no error or traceback output; every image loads (figures wider than
  :data:`MIN_FIGURE_WIDTH` px); every formula typeset (no MathJax error, no raw ``$$``,
  ``\\(`` or ``\\[`` left in the visible text); every embedded 3D scene (an iframe) draws
  a canvas that is not blank; every collapsed cell (``<details>``, e.g. "Show the
  solution") opens and closes; and ``search.html?q=WORD`` lists results.
- **offline, in the files** (:func:`link_check`, :func:`download_check`): every local
  ``href``/``src`` names a file of the tree and every ``#anchor`` an id of its target page;
  every chapter page offers its notebook (``.ipynb``) for download, and the file exists.

Chromium runs with ``--headless --no-sandbox --disable-gpu`` (WebGL in software), the
flags of the viewer's screenshot test, in its own process group (killed afterwards: helper
processes may outlive the browser); a page without a verdict in time is opened once more
before it fails.
"""
from __future__ import annotations

import argparse
import html
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import urllib.parse
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

from .errors import NmsmError

#: width (px) a figure image must exceed to count as drawn
MIN_FIGURE_WIDTH = 50
#: time (ms) the checking script waits for MathJax, scenes and search results (a scene
#: is drawn in software: seconds on an idle machine, a minute on a loaded one)
PAGE_DEADLINE_MS = 90000
#: id of the element the checking script writes its verdict into
VERDICT_ID = "nmsm-check-verdict"


@dataclass(frozen=True)
class Failure:
    """One failed check: the page (relative to the HTML folder) and what failed."""

    page: str
    what: str

    def __str__(self) -> str:
        return f"{self.page}: {self.what}"


def chromium_path() -> str:
    """The headless Chromium executable; :class:`NmsmError` if none is installed."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        raise NmsmError("headless Chromium is needed: apt-get install -y chromium")
    return found


class Browser:
    """One headless Chromium driven through the DevTools protocol on a pipe
    (``--remote-debugging-pipe``: JSON messages ending in NUL on file descriptors 3 and 4);
    pages open in tabs, in real time. Use as a context manager; closing kills the
    browser's process group."""

    def __init__(self, window=(1280, 900)):
        import threading

        self._profile = tempfile.TemporaryDirectory(ignore_cleanup_errors=True)
        import fcntl

        to_browser, self._send_fd = os.pipe()
        self._read_fd, from_browser = os.pipe()
        # the child's ends above 9: putting them on 3 and 4 overwrites neither
        ends = []
        for fd in (to_browser, from_browser):
            ends.append(fcntl.fcntl(fd, fcntl.F_DUPFD, 10))
            os.close(fd)
        to_browser, from_browser = ends
        args = [chromium_path(), "--headless", "--no-sandbox", "--disable-gpu",
                "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync",
                "--allow-file-access-from-files", "--remote-debugging-pipe",
                f"--user-data-dir={self._profile.name}",
                f"--window-size={window[0]},{window[1]}", "about:blank"]
        # a Python wrapper puts the pipe ends on descriptors 3 and 4, then becomes Chromium
        wrapper = ("import os, sys\nos.dup2(int(sys.argv[1]), 3)\nos.dup2(int(sys.argv[2]), 4)\n"
                   "os.execv(sys.argv[3], sys.argv[3:])")
        self._proc = subprocess.Popen(
            [sys.executable, "-c", wrapper, str(to_browser), str(from_browser)] + args,
            pass_fds=(to_browser, from_browser), stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True)
        os.close(to_browser)
        os.close(from_browser)
        self._next, self._replies, self._lock = 0, {}, threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        buffer = b""
        while True:
            try:
                chunk = os.read(self._read_fd, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                with self._arrived:
                    self._replies[None] = "closed"
                    self._arrived.notify_all()
                return
            buffer += chunk
            *messages, buffer = buffer.split(b"\0")
            for raw in messages:
                message = json.loads(raw)
                if "id" in message:
                    with self._arrived:
                        self._replies[message["id"]] = message
                        self._arrived.notify_all()

    def send(self, method: str, params=None, session=None, timeout: float = 60.0) -> dict:
        """Send one command; its result (a protocol error raises :class:`NmsmError`)."""
        import time

        with self._lock:
            self._next += 1
            ident = self._next
        message = {"id": ident, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        os.write(self._send_fd, json.dumps(message).encode() + b"\0")
        end = time.monotonic() + timeout
        with self._arrived:
            while ident not in self._replies:
                left = end - time.monotonic()
                if None in self._replies or left <= 0:
                    raise NmsmError(f"Chromium gave no reply to {method} within {timeout:.0f} s"
                                    if left <= 0 else "Chromium ended")
                self._arrived.wait(left)
            reply = self._replies.pop(ident)
        if "error" in reply:
            raise NmsmError(f"Chromium: {method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def page_value(self, url: str, expression: str, timeout: float) -> str | None:
        """Open ``url`` in a new tab and evaluate ``expression`` every half second until it
        gives a string (returned) or ``timeout`` s have passed (None); the tab is closed."""
        import time

        target = self.send("Target.createTarget", {"url": url})["targetId"]
        try:
            session = self.send("Target.attachToTarget", {"targetId": target,
                                                          "flatten": True})["sessionId"]
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                try:
                    value = self.send("Runtime.evaluate", {"expression": expression,
                                                           "returnByValue": True},
                                      session, timeout=max(1.0, end - time.monotonic()))
                except NmsmError:
                    return None
                found = value.get("result", {}).get("value")
                if isinstance(found, str):
                    return found
                time.sleep(0.5)
            return None
        finally:
            try:
                self.send("Target.closeTarget", {"targetId": target}, timeout=20)
            except NmsmError:
                pass

    def close(self):
        try:
            os.killpg(self._proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self._proc.wait()
        for fd in (self._send_fd, self._read_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        self._profile.cleanup()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------- the checking script

#: makes WebGL keep its last frame, so the checking script can read a scene's pixels
#: (inserted first into every embedded scene's document)
KEEP_FRAME_JS = """(function(){var g=HTMLCanvasElement.prototype.getContext;
HTMLCanvasElement.prototype.getContext=function(t,o){if(/webgl/.test(t)){
o=Object.assign({},o||{},{preserveDrawingBuffer:true});window.__nmsmWebGL=(window.__nmsmWebGL||0)+1;}
return g.call(this,t,o);};})();"""

CHECK_JS = r"""
(function () {
  var CFG = window.NMSM_CHECK, t0 = Date.now(), mathDone = false, mathQueued = false;
  function root() { return document.querySelector('article') || document.body; }
  function label(el) { return (el.textContent || '').replace(/\s+/g, ' ').trim().slice(0, 60); }
  function rawText() {
    var c = root().cloneNode(true);
    c.querySelectorAll('pre, code, script, style, textarea, .highlight, .MathJax, ' +
      '.MathJax_Display, .MathJax_Preview, .MathJax_CHTML, .MathJax_SVG, mjx-container, ' +
      '#search-results, #' + CFG.verdict).forEach(function (e) { e.remove(); });
    return c.textContent;
  }
  function sceneState(f) {   // 'drawn', 'blank (...)', 'no canvas', 'not readable'
    var doc = null;
    try { doc = f.contentDocument; } catch (e) { doc = null; }
    if (!doc) return 'not readable';
    var best = 'no canvas';
    doc.querySelectorAll('canvas').forEach(function (c) {
      if (best === 'drawn' || !c.width || !c.height) return;
      var w = Math.min(160, c.width), h = Math.max(1, Math.round(c.height * w / c.width));
      var s = document.createElement('canvas'); s.width = w; s.height = h;
      var ctx = s.getContext('2d');
      try { ctx.drawImage(c, 0, 0, w, h); } catch (e) { best = 'unreadable'; return; }
      var d = ctx.getImageData(0, 0, w, h).data, n = 0;
      for (var i = 0; i < d.length; i += 4) {
        if (Math.abs(d[i] - d[0]) + Math.abs(d[i+1] - d[1]) + Math.abs(d[i+2] - d[2]) +
            Math.abs(d[i+3] - d[3]) > 48) n++;
      }
      best = n > 0.01 * w * h ? 'drawn' : 'blank (' + c.width + 'x' + c.height + ' px, ' +
        n + ' of ' + (w * h) + ' sampled pixels differ from the corner, ' +
        (f.contentWindow.__nmsmWebGL || 0) + ' WebGL context(s))';
    });
    return best;
  }
  // the scenes (their srcdoc held back by instrument()) are drawn one at a time, after the
  // rest of the page is typeset: a scene draws continuously on the page's own thread
  var sceneResults = [], sceneStart = 0;
  function nextScene() {   // true once every scene has been drawn (or given up)
    var f = document.querySelector('iframe[data-nmsm-srcdoc]');
    if (!f) return true;
    if (!f.hasAttribute('srcdoc')) {
      f.style.cssText = 'position:fixed;top:0;left:0;width:320px;height:240px;' +
                        'z-index:10000;border:none';
      f.setAttribute('srcdoc', f.getAttribute('data-nmsm-srcdoc'));
      sceneStart = Date.now();
      return false;
    }
    var state = sceneState(f);
    if (state === 'drawn' || Date.now() - sceneStart > CFG.deadline) {
      sceneResults.push(['scene ' + (sceneResults.length + 1), state]);
      f.remove();   // stop drawing
    }
    return false;
  }
  function mathState() {
    if (!document.querySelector('.math.notranslate')) return 'none';
    var MJ = window.MathJax;
    if (MJ && MJ.Hub && MJ.Hub.Register && !mathQueued) {   // MathJax 2: after its typeset
      mathQueued = true;
      MJ.Hub.Register.StartupHook('End', function () {
        MJ.Hub.Queue(function () { mathDone = true; });
      });
    }
    if (MJ && MJ.startup && MJ.startup.promise && !mathQueued) {
      mathQueued = true; MJ.startup.promise.then(function () { mathDone = true; });
    }
    return mathDone ? 'done' : 'pending';
  }
  function searchState() {
    if (!CFG.query || !document.getElementById('search-results')) return null;
    return document.querySelectorAll('#search-results li').length;
  }
  function toggles(problems) {
    root().querySelectorAll('details').forEach(function (d) {
      var s = d.querySelector('summary'), name = s ? label(s) : 'a collapsed cell';
      if (!s) { problems.push('collapsed cell without a summary'); return; }
      var body = Array.prototype.filter.call(d.children, function (c) { return c !== s; })[0];
      var was = d.open;
      if (was) { problems.push("'" + name + "' is open before it is clicked"); s.click(); }
      s.click();
      if (!d.open || (body && body.getBoundingClientRect().height <= 0))
        problems.push("'" + name + "' does not open when clicked");
      s.click();
      if (d.open) problems.push("'" + name + "' does not close when clicked again");
    });
  }
  function verdict(late) {
    var p = [], r = root();
    r.querySelectorAll('.output.traceback, .output.error, .traceback').forEach(function (e) {
      p.push('error output: ' + label(e));
    });
    r.querySelectorAll('.cell_output, .output').forEach(function (e) {
      if (e.matches('.traceback, .error') || e.closest('.traceback, .error') ||
          e.querySelector('.traceback, .error')) return;
      if (/Traceback \(most recent call last\)/.test(e.textContent) ||
          (e.matches('.stderr') && /Error|Exception/.test(e.textContent)))
        p.push('error output: ' + label(e));
    });
    r.querySelectorAll('img').forEach(function (im) {
      var src = im.getAttribute('src') || '';
      if (!im.complete || !im.naturalWidth) p.push('image ' + src.slice(0, 80) + ' did not load');
      else if (im.closest('.cell_output, figure, .figure') && im.naturalWidth <= CFG.minWidth)
        p.push('figure ' + src.slice(0, 80) + ' is only ' + im.naturalWidth + ' px wide');
    });
    var m = mathState();
    if (m === 'pending') p.push('MathJax did not typeset the equations');
    if (r.querySelector('.MathJax_Error, merror, mjx-merror'))
      p.push('MathJax error: ' + label(r.querySelector('.MathJax_Error, merror, mjx-merror')));
    if (m !== 'none') {
      var untyped = Array.prototype.filter.call(r.querySelectorAll('.math.notranslate'), function (e) {
        return !e.querySelector('script[type^="math/tex"], .MathJax, .MathJax_Display, ' +
                                'mjx-container, .MathJax_CHTML, .MathJax_SVG, .MathJax_MathML, math');
      });
      if (untyped.length) p.push(untyped.length + ' equation(s) not typeset, the first: ' +
                                 label(untyped[0]));
    }
    var raw = rawText(), found = raw.match(/\$\$|\\\(|\\\)|\\\[|\\\]|\\begin\{|\$(?=\S)[^$]*\\[a-zA-Z]+[^$]*\$/);
    if (found) {
      var at = raw.indexOf(found[0]);
      p.push('raw TeX in the text: "' + raw.slice(Math.max(0, at - 20), at + 30).replace(/\s+/g, ' ') + '"');
    }
    sceneResults.forEach(function (s) { if (s[1] !== 'drawn') p.push(s[0] + ': ' + s[1]); });
    toggles(p);
    var q = searchState();
    if (q !== null && q === 0) p.push("search for '" + CFG.query + "' listed no results");
    var out = {problems: p, scenes: sceneResults.length, images: r.querySelectorAll('img').length,
               toggles: r.querySelectorAll('details').length, results: q,
               equations: r.querySelectorAll('.math.notranslate').length, ms: Date.now() - t0, late: late};
    var pre = document.createElement('pre'); pre.id = CFG.verdict;
    pre.textContent = JSON.stringify(out);
    document.body.appendChild(pre);
  }
  var typesetEnd = null;
  function poll() {
    var now = Date.now();
    if (typesetEnd === null) {
      var ready = mathState() !== 'pending' && document.readyState === 'complete' &&
                  (searchState() === null || searchState() > 0);
      if (ready || now - t0 > CFG.deadline) typesetEnd = now;
    }
    if (typesetEnd !== null && nextScene()) { verdict(now - t0 > CFG.deadline); return; }
    setTimeout(poll, 250);
  }
  function start() { setTimeout(poll, 250); }
  if (document.readyState === 'complete') start(); else window.addEventListener('load', start);
})();
"""

_REDIRECT = re.compile(r'<meta[^>]+http-equiv="refresh"', re.I)
_SRCDOC = re.compile(r'srcdoc="([^"]*)"')


def instrument(page_html: str, query: str | None = None,
               deadline_ms: int = PAGE_DEADLINE_MS) -> str:
    """``page_html`` with the checking script before ``</body>`` and, in every embedded
    scene (``<iframe srcdoc>``), :data:`KEEP_FRAME_JS` first."""
    keep = html.escape(f"<script>{KEEP_FRAME_JS}</script>", quote=True)

    def scene(m):
        doc = m.group(1)
        head = re.search(r"&lt;head[^&]*&gt;", doc)
        at = head.end() if head else 0
        return f'data-nmsm-srcdoc="{doc[:at]}{keep}{doc[at:]}"'

    page_html = _SRCDOC.sub(scene, page_html)
    config = json.dumps({"verdict": VERDICT_ID, "query": query, "deadline": deadline_ms,
                         "minWidth": MIN_FIGURE_WIDTH})
    script = f"<script>window.NMSM_CHECK = {config};{CHECK_JS}</script>"
    at = page_html.rfind("</body>")
    return page_html + script if at < 0 else page_html[:at] + script + page_html[at:]


def read_verdict(dom: str) -> dict | None:
    """The checking script's verdict in a page's printed DOM, or None if it wrote none."""
    m = re.search(rf'<pre id="{VERDICT_ID}"[^>]*>(.*?)</pre>', dom, flags=re.S)
    return None if m is None else json.loads(html.unescape(m.group(1)))


def pages_to_check(html_dir: Path) -> list[str]:
    """The book's pages (relative paths): every HTML page but the generated index."""
    skip = {"genindex.html", "search.html", "py-modindex.html"}
    return sorted(str(p.relative_to(html_dir)) for p in Path(html_dir).rglob("*.html")
                  if p.name not in skip and not p.relative_to(html_dir).parts[0].startswith("_")
                  and not _REDIRECT.search(p.read_text(encoding="utf-8", errors="replace")[:2000]))


def _copy_tree(source: Path, target: Path) -> None:
    """A copy of the HTML tree (hard links where possible: the pages are rewritten)."""
    def link(src, dst):
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    shutil.copytree(source, target, copy_function=link)


#: the verdict's text, or null while the checking script has not written it
VERDICT_JS = f"(function(){{var e=document.getElementById('{VERDICT_ID}');" \
             "return e ? e.textContent : null;})()"


def _check_one(browser: Browser, work: Path, page: str, query: str | None,
               wait_seconds: float, attempts: int = 2) -> list[Failure]:
    url = (work / page).as_uri() + (f"?q={urllib.parse.quote(query)}" if query else "")
    for _ in range(attempts):
        text = browser.page_value(url, VERDICT_JS, wait_seconds)
        if text is not None:
            return [Failure(page, p) for p in json.loads(text)["problems"]]
    return [Failure(page, f"no verdict from the browser within {wait_seconds:.0f} s "
                          f"({attempts} attempts)")]


def browser_check(html_dir, pages=None, query: str = "synergy", jobs: int = 2,
                  deadline_ms: int = PAGE_DEADLINE_MS, wait_seconds: float | None = None
                  ) -> list[Failure]:
    """Open every page (default :func:`pages_to_check`, plus ``search.html?q=query`` if the
    tree has a search page) in headless Chromium, ``jobs`` tabs at once; return the
    failures. A page's script waits up to ``deadline_ms`` for MathJax, its scenes and the
    search results; a page without a verdict after ``wait_seconds`` (default: the deadline
    plus a minute) is opened once more, then fails."""
    html_dir = Path(html_dir)
    if not (html_dir / "index.html").is_file() and pages is None:
        raise NmsmError(f"{html_dir}: no built book here (index.html is missing)")
    chromium_path()
    wait = deadline_ms / 1000 + 60 if wait_seconds is None else wait_seconds
    pages = list(pages if pages is not None else pages_to_check(html_dir))
    with tempfile.TemporaryDirectory(prefix="nmsm-book-check-") as tmp:
        work = Path(tmp) / "html"
        _copy_tree(html_dir, work)
        jobs_list = [(p, None) for p in pages]
        if query and (html_dir / "search.html").is_file():
            jobs_list.append(("search.html", query))
        for page, q in jobs_list:
            target = work / page
            if not target.is_file():
                raise NmsmError(f"{html_dir / page}: no such page")
            text = instrument(target.read_text(encoding="utf-8"), q, deadline_ms)
            target.unlink()                       # a hard link: do not write through it
            target.write_text(text, encoding="utf-8")
        with Browser() as browser, ThreadPoolExecutor(max_workers=max(1, int(jobs))) as pool:
            results = list(pool.map(
                lambda pq: _check_one(browser, work, pq[0], pq[1], wait), jobs_list))
    return [f for r in results for f in r]


# --------------------------------------------------------------------- offline checks

class _Page(HTMLParser):
    """The ids (and names) of a page and its local references (tag, attribute, value)."""

    REFS = {("a", "href"), ("link", "href"), ("img", "src"), ("script", "src"),
            ("iframe", "src"), ("source", "src"), ("embed", "src"), ("video", "src")}

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.ids, self.refs = set(), []

    def handle_starttag(self, tag, attrs):
        for key, value in attrs:
            if key in ("id", "name") and value:
                self.ids.add(value)
            elif (tag, key) in self.REFS and value is not None:
                self.refs.append((tag, key, value))

    handle_startendtag = handle_starttag


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8", errors="replace"))
    page.close()
    return page


_EXTERNAL = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*:|//)")


def link_check(html_dir) -> list[Failure]:
    """Every local ``href``/``src`` of every page names an existing file, and every
    ``#anchor`` an id (or name) of its target page."""
    html_dir = Path(html_dir).resolve()
    pages = sorted(html_dir.rglob("*.html"))
    if not pages:
        raise NmsmError(f"{html_dir}: no HTML pages to check")
    parsed, failures = {}, []

    def ids_of(path: Path):
        if path not in parsed:
            parsed[path] = _parse(path)
        return parsed[path].ids

    for path in pages:
        if path.relative_to(html_dir).parts[0] in ("_static", "_sources"):
            continue                 # the theme's templates and the sources: not pages
        rel = str(path.relative_to(html_dir))
        ids_of(path)
        for tag, key, value in parsed[path].refs:
            value = value.strip()
            if not value or _EXTERNAL.match(value) or value == "#":
                continue
            target, _, anchor = value.partition("#")
            target = urllib.parse.unquote(target.split("?", 1)[0])
            file = (path.parent / target).resolve() if target else path
            if file.is_dir():
                file = file / "index.html"
            if not file.is_file():
                failures.append(Failure(rel, f'<{tag} {key}="{value}">: no file {target}'))
                continue
            if anchor and file.suffix == ".html":
                if html_dir not in file.parents:
                    continue
                if urllib.parse.unquote(anchor) not in ids_of(file):
                    where = "this page" if file == path else str(file.relative_to(html_dir))
                    failures.append(Failure(rel, f'<{tag} {key}="{value}">: no anchor '
                                                 f'#{anchor} in {where}'))
    return failures


def download_check(html_dir, chapters=None) -> list[Failure]:
    """Every page made from a notebook (its ``_sources/<page>.ipynb`` exists, or it lies in
    ``notebooks/``) offers a download link to a ``.ipynb`` file that exists."""
    html_dir = Path(html_dir).resolve()
    failures = []
    for path in sorted(html_dir.rglob("*.html")):
        rel = path.relative_to(html_dir)
        if rel.parts[0].startswith("_"):
            continue
        source = html_dir / "_sources" / rel.with_suffix(".ipynb")
        if not (source.is_file() or rel.parts[0] == "notebooks"):
            continue
        links = [v for tag, key, v in _parse(path).refs
                 if tag == "a" and v.split("?")[0].split("#")[0].endswith(".ipynb")]
        if not links:
            failures.append(Failure(str(rel), "offers no .ipynb download"))
            continue
        for value in links:
            target = (path.parent / urllib.parse.unquote(value.split("#")[0])).resolve()
            if not target.is_file():
                failures.append(Failure(str(rel), f"its download {value} does not exist"))
    return failures


def check_book(html_dir, browser: bool = True, jobs: int = 2, query: str = "synergy",
               log=print) -> list[Failure]:
    """All checks of a built book (links, downloads, and with ``browser`` the browser
    test); logs a line per kind and returns the failures."""
    import time

    html_dir = Path(html_dir)
    if not (html_dir / "index.html").is_file():
        raise NmsmError(f"{html_dir}: no built book here (index.html is missing)")
    failures = []
    for name, run in (("links", lambda: link_check(html_dir)),
                      ("downloads", lambda: download_check(html_dir))) + \
            ((("browser", lambda: browser_check(html_dir, query=query, jobs=jobs)),)
             if browser else ()):
        t0 = time.perf_counter()
        found = run()
        log(f"book check, {name}: {len(found)} problem(s) in {time.perf_counter() - t0:.0f} s")
        failures += found
    return failures


def main(argv=None) -> int:
    """The command line (see the module's docstring); exit code 1 if any check failed."""
    from .book import REPO

    parser = argparse.ArgumentParser(prog="python -m nmsm.book_check",
                                     description="check the built book in a browser and "
                                                 "its internal links")
    parser.add_argument("html_dir", nargs="?", default=str(REPO / "book" / "_build" / "html"))
    parser.add_argument("--jobs", "-j", type=int, default=2,
                        help="pages opened at once (default 2)")
    parser.add_argument("--query", default="synergy", help="word the search page must find")
    parser.add_argument("--no-browser", action="store_true",
                        help="only the offline checks (links, downloads)")
    args = parser.parse_args(argv)
    try:
        failures = check_book(args.html_dir, browser=not args.no_browser, jobs=args.jobs,
                              query=args.query)
    except NmsmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for failure in failures:
        print(f"FAILED {failure}")
    print(f"book check: {'no problems' if not failures else f'{len(failures)} problem(s)'}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
