"""Build the tutorial book: execute the chapters in parallel, then render them with Jupyter Book.

``nmsm book`` runs :func:`build_book`:

1. every chapter listed in ``book/_toc.yml`` is executed by its own Jupyter kernel
   (nbclient, one process per chapter), ``jobs`` at a time (default: all cores),
   longest first, in the
   ``notebooks/`` folder as working directory, exactly as Jupyter Book would run it;
   a failing cell stops the build with the chapter and the cell's error named;
2. the executed notebooks are copied with the book's pages into a staging folder
   (``book/_build/_executed``) and Jupyter Book 1.x renders that folder without executing
   anything again (``execute_notebooks: off``) into ``book/_build/html``; interactive
   controls (ipywidgets) are left out of the static pages, which show each control's
   default figure instead.

Each chapter's execution time is printed, compared with its budget (2 minutes per second
of the calibration loop, :func:`calibration_loop_seconds`) and written to
``book/_build/chapter_times.json``. Before it starts, the build prints an estimate of its
duration on this machine from ``book/chapter_times.json`` (chapter times measured once,
with the calibration loop's time on that machine) scaled by this machine's loop time.

Chapters quote the numbers of their runs in the text through :func:`glue` (myst-nb's glue
with plain Python values), so the rendered prose shows what the executed cells computed.

``python -m nmsm.book_check`` then checks the built book as a learner sees it (headless
Chromium: errors, figures, equations, 3D scenes, solution toggles, search; and offline:
internal links, anchors, the notebook downloads), see :mod:`nmsm.book_check`.

The chapters are independent (each computes or loads what it needs and writes only into
its own temporary folders), so the order and the number of parallel kernels change the
wall time, not the results. Kernels run with one BLAS thread each
(``OPENBLAS_NUM_THREADS=1`` unless set), so parallel chapters do not oversubscribe cores.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from .errors import DataError, NmsmError

REPO = Path(__file__).resolve().parent.parent

def glue(name: str, value, display: bool = False) -> None:
    """Record ``value`` under ``name`` for a chapter's text (myst-nb's ``glue``), as a plain
    Python value: a NumPy scalar or one-element array becomes a Python ``float``/``int``/
    ``bool``, so that ``{glue:text}`name:.2f``` formats it and the page shows ``1.23``, not
    ``np.float64(1.23)``; strings and Python numbers pass unchanged. ``display=False`` (the
    default) keeps the value out of the cell's output. A value with more than one element
    raises :class:`~nmsm.errors.DataError` naming the glue name."""
    from myst_nb import glue as myst_glue

    myst_glue(name, plain_value(name, value), display=display)


def plain_value(name: str, value):
    """``value`` as the Python scalar :func:`glue` records (see there); ``name`` is the glue
    name, quoted in the error for a value that is not one number or string."""
    if type(value) in (str, bool, int, float):   # np.float64 is a float subclass: converted
        return value
    import numpy as np

    array = np.asarray(value)
    if array.size != 1 or array.dtype == object:
        raise DataError(f"glue '{name}': a chapter's text quotes one number or string, "
                        f"not a value of shape {array.shape} and type {type(value).__name__}")
    return array.reshape(()).item()


#: execution budget of one chapter, seconds per second of calibration-loop time
CHAPTER_BUDGET_PER_LOOP_SECOND = 120.0


def calibration_loop_seconds(repeats: int = 1) -> float:
    """Wall time (s) of the machine-speed calibration loop used throughout the project,
    ``time python3 -c "exec('s=0\\nfor i in range(10**7): s+=i*i')"`` (a fresh interpreter,
    start-up included; about 1 s on a fast machine, 4 s on a slow one). The smallest of
    ``repeats`` runs."""
    code = "exec('s=0\\nfor i in range(10**7): s+=i*i')"
    best = float("inf")
    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True)
        best = min(best, time.perf_counter() - t0)
    return best


def chapter_paths(root: Path = REPO, toc: Path | None = None) -> list[Path]:
    """The notebooks listed in the table of contents, in book order."""
    import yaml

    toc = Path(toc) if toc is not None else root / "book" / "_toc.yml"
    spec = yaml.safe_load(toc.read_text())
    files = [entry["file"] for entry in spec.get("chapters", [])]
    for part in spec.get("parts", []):
        files += [entry["file"] for entry in part.get("chapters", [])]
    paths = []
    for name in files:
        path = root / (name if name.endswith(".ipynb") else name + ".ipynb")
        if path.is_file():
            paths.append(path)
        elif not (root / (name + ".md")).is_file():
            raise NmsmError(f"{toc}: chapter '{name}' has no notebook or page at {path}")
    return paths


def schedule(durations: dict, jobs: int) -> tuple[list, float]:
    """Longest-first order of the chapters and the resulting makespan (s) on ``jobs``
    parallel workers (each chapter goes to the worker that frees first)."""
    order = sorted(durations, key=lambda k: (-durations[k], k))
    workers = [0.0] * max(1, int(jobs))
    for name in order:
        i = min(range(len(workers)), key=workers.__getitem__)
        workers[i] += durations[name]
    return order, max(workers)


def reference_times(root: Path = REPO) -> dict | None:
    """``book/chapter_times.json``: measured chapter times, the loop time and the number of
    kernels (cores) they go with."""
    path = root / "book" / "chapter_times.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        return dict(loop_seconds=float(data["loop_seconds"]),
                    chapters={str(k): float(v) for k, v in data["chapters"].items()},
                    render_seconds=float(data.get("render_seconds", 0.0)),
                    jobs=int(data.get("jobs", os.cpu_count() or 1)))
    except (ValueError, KeyError, TypeError) as exc:
        raise NmsmError(f"{path}: not a chapter-times file ({exc})") from exc


def estimate_seconds(reference: dict, loop_seconds: float, jobs: int,
                     chapters: list[str] | None = None) -> float:
    """Estimated wall time (s) of an executed build here: the reference chapter times scaled
    by this machine's calibration-loop time, scheduled longest-first on ``jobs`` kernels,
    plus the rendering time (scaled too)."""
    scale = loop_seconds / reference["loop_seconds"]
    times = {k: v * scale for k, v in reference["chapters"].items()
             if chapters is None or k in chapters}
    return schedule(times, jobs)[1] + reference["render_seconds"] * scale


class ChapterTimeout(NmsmError):
    """A cell of a chapter gave no reply within the cell timeout."""


def execute_notebook(path, target, timeout: int = 900) -> float:
    """Execute one notebook with its own kernel (working directory: its folder) and write
    the executed copy to ``target``, also when a cell fails; return the seconds it took.
    Raises :class:`NmsmError` with the failing cell's error."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    path, target = Path(path), Path(target)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    # no mimic of the Output widget: nbclient's mimic answers the kernel on the shell
    # channel while it waits there for the cell's reply, and with figures shown inside
    # `interact` that reply was sometimes never seen (the chapter hung, its kernel idle);
    # without it a widget's outputs stay in the cell's outputs, so the static page shows
    # the figure a live control would draw
    client.widget_registry = {}
    t0 = time.perf_counter()
    error = None
    try:
        client.execute()
    except (CellExecutionError, CellTimeoutError) as exc:
        error = exc
    target.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, target)
    if isinstance(error, CellTimeoutError):
        raise ChapterTimeout(f"chapter {path.name}: a cell gave no reply within {timeout} s:"
                             f"\n{error}")
    if error is not None:
        raise NmsmError(f"chapter {path.name} failed to execute:\n{error}")
    return time.perf_counter() - t0


#: starts the error message of a chapter's process on its stderr (after kernel warnings)
MARK = "nmsm-book-error: "


def _execute_in_process(path: Path, target: Path, timeout: int) -> tuple[float, str | None,
                                                                         bool]:
    """:func:`execute_notebook` in a fresh interpreter (one process per chapter: kernels
    and their clients never share a process); returns (seconds, error message or None,
    whether the error was a cell timeout)."""
    code = ("import sys\nfrom nmsm.book import ChapterTimeout, MARK, execute_notebook\n"
            "from nmsm.errors import NmsmError\n"
            "try:\n    print(execute_notebook(sys.argv[1], sys.argv[2], int(sys.argv[3])))\n"
            "except NmsmError as exc:\n    sys.stderr.write('\\n' + MARK + str(exc))\n"
            "    sys.exit(4 if isinstance(exc, ChapterTimeout) else 3)\n")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, str(path), str(target), str(timeout)],
                          capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode == 0:
        return float(proc.stdout.strip().splitlines()[-1]), None, False
    message = proc.stderr.split(MARK, 1)[-1].strip() if proc.returncode in (3, 4) else \
        f"chapter {path.name}: the executing process ended with code {proc.returncode}:\n" \
        f"{proc.stderr.strip()[-3000:]}"
    return elapsed, message, proc.returncode == 4


def execute_notebooks(paths: list[Path], out_dir: Path, jobs: int | None = None,
                      timeout: int = 900, order_hint: dict | None = None,
                      budget: float | None = None, log=print) -> dict:
    """Execute ``paths`` (notebooks), ``jobs`` at once, each in its own process and kernel;
    write each executed notebook to ``out_dir/<its folder name>/<file>``; return
    ``{stem: seconds}``.

    ``order_hint`` (``{stem: seconds}``) orders the work longest first. A cell error stops
    scheduling further chapters and raises :class:`NmsmError` naming the chapter and the
    error; the partly executed notebook is still written for inspection. A chapter whose
    cell gives no reply within ``timeout`` s is executed once more (logged) before it
    counts as failed.
    """
    jobs = max(1, int(jobs or os.cpu_count() or 1))
    hint = order_hint or {}
    paths = sorted(paths, key=lambda p: (-hint.get(p.stem, 0.0), paths.index(p)))
    out_dir = Path(out_dir)
    times, failures = {}, []
    stop = threading.Event()
    lock = threading.Lock()

    def run(path: Path):
        if stop.is_set():
            return
        target = out_dir / path.parent.name / path.name
        elapsed, error, timed_out = _execute_in_process(path, target, timeout)
        if timed_out and not stop.is_set():
            # a cell without a reply (a lost kernel message, not an error of the chapter):
            # the chapter runs once more from the start with a new kernel; a second
            # timeout fails the build
            log(f"{error.splitlines()[0]} executing the chapter again")
            again, error, _ = _execute_in_process(path, target, timeout)
            elapsed += again
        with lock:
            if error is not None:
                stop.set()
                failures.append(error)
                log(f"chapter {path.stem}: FAILED after {elapsed:.0f} s")
            else:
                times[path.stem] = elapsed
                over = "" if budget is None or elapsed <= budget else \
                    f"  (over its budget of {budget:.0f} s)"
                log(f"chapter {path.stem}: {elapsed:.0f} s{over}")

    with ThreadPoolExecutor(max_workers=jobs) as pool:   # threads only wait for processes
        for future in as_completed([pool.submit(run, p) for p in paths]):
            future.result()
    if failures:
        raise NmsmError(failures[0])
    return times


def generated_config(build: Path, config_file: Path) -> Path:
    """The book's ``_config.yml`` plus what only a build knows: a local MathJax, the book's
    style sheets (``book/_static``), and no execution by Jupyter Book (the chapters were
    executed before; their stored outputs are rendered).

    MathJax comes from the ``jupyter-server-mathjax`` package (MathJax 2.7 with its fonts)
    and is copied next to the pages, so equations render without a network connection.
    """
    import yaml

    build.mkdir(parents=True, exist_ok=True)
    config = yaml.safe_load(Path(config_file).read_text())
    config.setdefault("execute", {})["execute_notebooks"] = "off"
    sphinx_config = config.setdefault("sphinx", {}).setdefault("config", {})
    # the book's own style sheets (book/_static) and MathJax share one static folder
    static = build / "_local_static"
    static.mkdir(parents=True, exist_ok=True)
    own_static = Path(config_file).parent / "_static"
    if own_static.is_dir():
        shutil.copytree(own_static, static, dirs_exist_ok=True)
    sphinx_config["html_static_path"] = [str(static)]
    try:
        import jupyter_server_mathjax
    except ImportError:
        print("jupyter-server-mathjax not installed: equations need MathJax from the web")
    else:
        source = Path(jupyter_server_mathjax.__file__).parent / "static"
        target = static / "mathjax"
        if not (target / "MathJax.js").is_file():
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(source, target)
        sphinx_config["mathjax_path"] = "mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML-full"
        # MathJax 2 configuration equivalent to the MathJax 3 one Jupyter Book uses
        # (myst-nb marks notebook sections tex2jax_ignore and each formula "math")
        sphinx_config["mathjax3_config"] = None
        sphinx_config["mathjax2_config"] = {
            "tex2jax": {
                "inlineMath": [["\\(", "\\)"]],
                "displayMath": [["\\[", "\\]"]],
                "processEscapes": True,
                "processClass": "tex2jax_process|mathjax_process|math|output_area",
                "ignoreClass": "tex2jax_ignore|mathjax_ignore",
            },
            "messageStyle": "none",
            # the package ships the STIX-Web fonts only: with MathJax's default (TeX
            # fonts) a prime (f', f'') fails with "[Math Processing Error]" in Chromium
            "HTML-CSS": {"availableFonts": ["STIX"], "preferredFont": "STIX",
                         "webFont": "STIX-Web", "imageFont": None},
        }
    path = build / "_config_generated.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def _stage(root: Path, executed: Path, stage: Path) -> None:
    """Copy the book's pages (``book/`` without its build) and the executed notebooks
    (over the originals) into ``stage``, the source folder Jupyter Book renders."""
    shutil.rmtree(stage, ignore_errors=True)
    shutil.copytree(root / "book", stage / "book",
                    ignore=shutil.ignore_patterns("_build", "_config.yml"))
    notebooks = root / "notebooks"
    if notebooks.is_dir():
        shutil.copytree(notebooks, stage / "notebooks",
                        ignore=shutil.ignore_patterns(".ipynb_checkpoints", "__pycache__"))
    if executed.is_dir():
        shutil.copytree(executed, stage, dirs_exist_ok=True)
        for path in stage.rglob("*.ipynb"):
            _without_widgets(path)


WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"


def _without_widgets(path: Path) -> None:
    """Drop the interactive controls (ipywidgets views and their stored state) from an
    executed notebook in the staging folder: on a static page they need a kernel and
    JavaScript from a CDN, and show nothing offline. Each chapter draws the control's
    default figure as an ordinary output next to it, and says that the control works live
    in JupyterLab."""
    nb = json.loads(path.read_text())
    changed = nb.get("metadata", {}).pop("widgets", None) is not None
    for cell in nb.get("cells", []):
        outputs = cell.get("outputs")
        if outputs:
            kept = [o for o in outputs if WIDGET_VIEW not in o.get("data", {})]
            changed |= len(kept) != len(outputs)
            cell["outputs"] = kept
    if changed:
        path.write_text(json.dumps(nb, indent=1, ensure_ascii=False) + "\n")


def build_book(execute: bool = True, jobs: int | None = None, root: Path = REPO,
               timeout: int | None = None) -> Path:
    """Execute every chapter (``jobs`` kernels at once, default all cores) and build the
    HTML book into ``<root>/book/_build/html``; return its index page.

    ``execute=False`` renders the notebooks as stored (no outputs). Raises
    :class:`NmsmError` when a chapter fails or Jupyter Book reports an error.
    """
    import yaml

    root = Path(root)
    build = root / "book" / "_build"
    config_file = root / "book" / "_config.yml"
    jobs = max(1, int(jobs or os.cpu_count() or 1))
    t_start = time.perf_counter()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("NMSM_NO_PROGRESS", "1")
    # figures go into the notebook: a non-interactive backend inherited from the shell
    # (MPLBACKEND=Agg in CI) would stop the kernels from showing any figure
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    # set-ups several chapters share (the sample GCP grids, the sample muscles) are
    # computed once per build and loaded by the next chapter (nmsm.cache)
    os.environ.setdefault("NMSM_CACHE_DIR", str(build / "cache"))
    executed = build / "_executed"
    shutil.rmtree(executed, ignore_errors=True)
    times = {}
    if execute:
        chapters = chapter_paths(root)
        loop = calibration_loop_seconds(repeats=2)
        budget = CHAPTER_BUDGET_PER_LOOP_SECOND * loop
        reference = reference_times(root)
        hint = None
        line = f"calibration loop: {loop:.2f} s; {len(chapters)} chapters on {jobs} kernel(s), " \
               f"budget {budget:.0f} s each"
        if reference is not None:
            estimate = estimate_seconds(reference, loop, jobs, [p.stem for p in chapters])
            hint = reference["chapters"]
            line += f"; about {estimate / 60:.0f} minutes on this machine"
        print(line, flush=True)
        if timeout is None:
            timeout = int((yaml.safe_load(config_file.read_text()).get("execute") or {})
                          .get("timeout", 900))
        times = execute_notebooks(chapters, executed, jobs=jobs, timeout=timeout,
                                  order_hint=hint, budget=budget,
                                  log=lambda s: print(s, flush=True))
        t_exec = time.perf_counter() - t_start
        print(f"chapters executed in {t_exec:.0f} s", flush=True)
    stage = build / "_source"
    _stage(root, executed, stage)
    config = generated_config(build, config_file)
    cmd = [
        sys.executable, "-c",
        "import sys; from jupyter_book.cli.main import main; sys.exit(main())",
        "build", str(stage),
        "--config", str(config),
        "--toc", str(stage / "book" / "_toc.yml"),
        "--path-output", str(root / "book"),
        "-W", "-n", "--keep-going",
    ]
    t_render = time.perf_counter()
    proc = subprocess.run(cmd, cwd=stage, env=dict(os.environ))
    render = time.perf_counter() - t_render
    elapsed = time.perf_counter() - t_start
    print(f"book rendered in {render:.0f} s; book build took {elapsed:.0f} s")
    if proc.returncode != 0:
        raise NmsmError(f"the book build failed (exit code {proc.returncode}); see the log above")
    if execute:
        record = dict(loop_seconds=round(loop, 3), jobs=jobs, render_seconds=round(render, 1),
                      total_seconds=round(elapsed, 1),
                      chapters={k: round(v, 1) for k, v in sorted(times.items())})
        (build / "chapter_times.json").write_text(json.dumps(record, indent=1) + "\n")
    index = build / "html" / "index.html"
    print(f"book: {index}")
    return index
