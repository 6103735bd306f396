"""The workshop path through the book: one-day and two-day schedules built from the
measured chapter run times (``book/chapter_times.json``, see :mod:`nmsm.book`), the
chapters' objectives (their cells tagged ``objectives``), and a glossary of symbols.

A chapter's session = an introduction of its method (:data:`INTRODUCTION_MINUTES`) + its
cells run from a cold start (the measured time, rounded up to whole minutes) + the time
for its exercises (:data:`EXERCISE_MINUTES` each) and a short discussion
(:data:`DISCUSSION_MINUTES`). Coffee breaks come after at most :data:`BLOCK_MINUTES` of
sessions, lunch after the first session that ends past :data:`LUNCH_AFTER`.
"""
from __future__ import annotations

import html
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .errors import DataError

#: Minutes to introduce a chapter's method before running it.
INTRODUCTION_MINUTES = 20
#: Minutes per exercise (read, change the input, check, discuss the hint).
EXERCISE_MINUTES = 10
#: Minutes to discuss a chapter's results after its exercises.
DISCUSSION_MINUTES = 10
#: Longest stretch of sessions between two breaks (min).
BLOCK_MINUTES = 100
#: Coffee and lunch breaks (min); lunch after the first session ending past LUNCH_AFTER.
COFFEE_MINUTES, LUNCH_MINUTES, LUNCH_AFTER = 15, 60, "12:00"
#: Start of a workshop day.
DAY_START = "09:00"
#: The chapters of the one-day workshop: the personalization pipeline from data to
#: synergies and one prediction (the others are the second day's).
ONE_DAY = ("01_data_processing", "02_joint_model_personalization",
           "03_muscle_tendon_personalization", "05_neural_control_personalization",
           "06_tracking_optimization")
#: The two-day workshop: day 1 personalizes the model, day 2 predicts with it.
TWO_DAYS = (("00_sample_subject_in_3d", "01_data_processing", "02_joint_model_personalization",
             "03_muscle_tendon_personalization", "04_ground_contact_personalization",
             "05_neural_control_personalization"),
            ("06_tracking_optimization", "07_design_optimization", "08_metabolic_cost",
             "09_pelvic_sarcoma_study"))

#: Symbols of the book: (symbol in LaTeX, meaning, unit, chapters).
GLOSSARY = (
    (r"$t_f$", "duration of the gait cycle (heel strike to heel strike)", "s", "1"),
    (r"$f_c$", "filter cutoff frequency ($7/t_f$ markers and forces, $3.5/t_f$ EMG envelopes)", "Hz", "1"),
    (r"$G(f) = |H(f)|^2$", "gain of a forward-backward (zero-lag) filter", "-", "1"),
    (r"$q,\ \dot q,\ \ddot q$", "generalized coordinates (joint angles, pelvis translations) and their derivatives", "rad, m", "2, 6, 7"),
    (r"$\tau$", "joint moment (inverse dynamics, or produced by muscles / torque actuators)", "N m", "3, 5-8"),
    (r"$e,\ a$", "muscle excitation and activation", "0-1", "3, 5, 8"),
    (r"$\tau_\text{act}$", "activation time constant (deactivation: 4x longer)", "s", "3"),
    (r"$F^o_M$", "maximum isometric force of a muscle", "N", "3, 7-9"),
    (r"$l^o_M,\ l^s_T$", "optimal fibre length, tendon slack length", "m", "3, 8"),
    (r"$\tilde l_M,\ \tilde v_M$", r"fibre length and velocity normalized by $l^o_M$ (velocity also by $v_\max$)", "-", "3, 8"),
    (r"$f_L,\ f_V,\ f_P$", "active force-length, force-velocity and passive force-length curves", "-", "3, 8"),
    (r"$\alpha$", "pennation angle", "rad", "3"),
    (r"$r$", "moment arm of a muscle about a coordinate", "m", "3, 5, 7"),
    (r"$k,\ c$", "stiffness and damping of a contact element", "N/m, s/m", "4, 6"),
    (r"$\mu$", "friction coefficient of a contact element", "-", "4"),
    (r"$W,\ C$", "synergy vectors (weights per muscle) and synergy activations (commands over time)", "-", "5, 7"),
    (r"$\text{VAF}$", "variance accounted for by a reconstruction", "%", "5"),
    (r"$N$", "number of mesh intervals of the direct collocation", "-", "6, 7"),
    (r"$\dot E$", "metabolic energy rate (heat + work) of a muscle or the body", "W", "8"),
    (r"$\sigma$", "specific tension (force per cross-sectional area)", "Pa", "8"),
    (r"$\text{CoT}$", "cost of transport: energy / (body mass x distance)", "J/kg/m", "8, 9"),
    (r"$s$", "strength scale of a muscle in a design (0 removes it)", "-", "7, 9"),
)


@dataclass
class Session:
    """One row of a schedule."""

    start: str
    end: str
    what: str
    chapter: str = ""
    exercises: int = 0


def _minutes(clock: str) -> int:
    h, m = clock.split(":")
    return 60 * int(h) + int(m)


def _clock(minutes: float) -> str:
    minutes = int(round(minutes))
    return f"{minutes // 60:02d}:{minutes % 60:02d}"


def chapter_run_seconds(root=None) -> dict:
    """{chapter: measured run time (s)} from ``book/chapter_times.json``."""
    from .book import REPO, reference_times

    times = reference_times(Path(root) if root is not None else REPO)
    if times is None:
        raise DataError("no measured chapter times: build the book once (`nmsm book`) and "
                        "copy book/_build/chapter_times.json to book/chapter_times.json",
                        path=(Path(root) if root is not None else REPO) / "book" / "chapter_times.json")
    return times["chapters"]


def _exercise_counts() -> dict:
    from .exercises import catalog

    counts = {}
    for ex in catalog().values():
        counts[ex.chapter] = counts.get(ex.chapter, 0) + 1
    return counts


def session_minutes(chapter: str, run_seconds: float, exercises: int) -> int:
    """Length (min) of a chapter's session."""
    return (INTRODUCTION_MINUTES + math.ceil(run_seconds / 60.0)
            + EXERCISE_MINUTES * exercises + DISCUSSION_MINUTES)


def day_schedule(chapters, run_seconds: dict, start: str = DAY_START) -> list:
    """The :class:`Session` rows of one day teaching ``chapters`` in order."""
    counts = _exercise_counts()
    rows, now, since_break, lunch = [], _minutes(start), 0, False
    for stem in chapters:
        if stem not in run_seconds:
            raise DataError(f"no measured run time for chapter '{stem}'", column=stem)
        n = counts.get(int(stem[:2]), 0)
        length = session_minutes(stem, run_seconds[stem], n)
        if since_break and since_break + length > BLOCK_MINUTES:
            pause, lunch_now = ((LUNCH_MINUTES, True) if not lunch and now >= _minutes(LUNCH_AFTER)
                                else (COFFEE_MINUTES, False))
            rows.append(Session(_clock(now), _clock(now + pause), "lunch" if lunch_now else "coffee"))
            lunch, now, since_break = lunch or lunch_now, now + pause, 0
        rows.append(Session(_clock(now), _clock(now + length), f"chapter {int(stem[:2])}",
                            stem, n))
        now, since_break = now + length, since_break + length
    return rows


def schedule_table(days, root=None) -> pd.DataFrame:
    """A schedule of several days (each a sequence of chapter stems) as a table: day,
    start, end, session, chapter title, exercises, chapter run time (s)."""
    run = chapter_run_seconds(root)
    titles = chapter_titles(root)
    rows = []
    for k, chapters in enumerate(days, 1):
        for s in day_schedule(chapters, run):
            rows.append({"day": k, "start": s.start, "end": s.end, "session": s.what,
                         "chapter": titles.get(s.chapter, ""), "exercises": s.exercises or "",
                         "run time (s)": round(run[s.chapter]) if s.chapter else ""})
    return pd.DataFrame(rows)


def one_day(root=None) -> pd.DataFrame:
    return schedule_table([ONE_DAY], root)


def two_days(root=None) -> pd.DataFrame:
    return schedule_table(TWO_DAYS, root)


def _notebooks(root=None) -> list:
    from .book import REPO

    folder = (Path(root) if root is not None else REPO) / "notebooks"
    paths = sorted(folder.glob("[0-9][0-9]_*.ipynb"))
    if not paths:
        raise DataError("no chapter notebooks", path=folder)
    return paths


def _cells(path: Path) -> list:
    try:
        return json.loads(path.read_text())["cells"]
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"not a notebook ({exc})", path=path) from None


def chapter_titles(root=None) -> dict:
    """{chapter stem: its title (the first heading)}."""
    out = {}
    for path in _notebooks(root):
        first = "".join(_cells(path)[0]["source"]).strip().splitlines()
        out[path.stem] = first[0].lstrip("# ").strip() if first else path.stem
    return out


def objectives(root=None) -> pd.DataFrame:
    """Every chapter's learning objectives (its cell tagged ``objectives``), one row each."""
    rows = []
    titles = chapter_titles(root)
    for path in _notebooks(root):
        for cell in _cells(path):
            if "objectives" in cell.get("metadata", {}).get("tags", []):
                for line in "".join(cell["source"]).splitlines():
                    if line.startswith("- "):
                        rows.append({"chapter": titles[path.stem], "you will": line[2:]})
    return pd.DataFrame(rows)


def exercise_table() -> pd.DataFrame:
    """The exercises of every chapter: chapter, number, title, kind."""
    from .exercises import catalog

    rows, seen = [], {}
    for ex in catalog().values():
        seen[ex.chapter] = seen.get(ex.chapter, 0) + 1
        rows.append({"exercise": f"{ex.chapter}.{seen[ex.chapter]}", "title": ex.title,
                     "answer": {"number": f"a number ({ex.unit})" if ex.unit else "a number",
                                "choice": "a choice", "series": "a plot"}[ex.kind]})
    return pd.DataFrame(rows)


def session_rule() -> str:
    """How a session's length is computed, in words (with this module's constants)."""
    return (f"Each chapter's session: {INTRODUCTION_MINUTES} min introducing the method, "
            f"the chapter's cells run once from a cold start (the measured run time), "
            f"{EXERCISE_MINUTES} min per exercise and {DISCUSSION_MINUTES} min discussing "
            f"the results. A {COFFEE_MINUTES}-min break follows at most {BLOCK_MINUTES} min "
            f"of sessions, a {LUNCH_MINUTES}-min lunch the first session ending after "
            f"{LUNCH_AFTER}; the day starts at {DAY_START}.")


def glossary() -> pd.DataFrame:
    """The symbols of the book: symbol, meaning, unit, chapters."""
    return pd.DataFrame(GLOSSARY, columns=["symbol", "meaning", "unit", "chapters"])


_DOLLAR_MATH = re.compile(r"\$([^$]+)\$")


def glossary_html() -> str:
    """:func:`glossary` as an HTML table whose formulas are marked for MathJax (a ``math``
    span each, as Sphinx marks the formulas of the text): a table in a cell's output is not
    parsed as Markdown, so ``$...$`` there would stay raw text."""
    def cell(text: str) -> str:
        out, at = [], 0
        for m in _DOLLAR_MATH.finditer(text):
            out.append(html.escape(text[at:m.start()]))
            out.append(f'<span class="math notranslate nohighlight">\\({html.escape(m.group(1))}'
                       f'\\)</span>')
            at = m.end()
        return "".join(out) + html.escape(text[at:])

    table = glossary()
    head = "".join(f"<th>{html.escape(c)}</th>" for c in table.columns)
    rows = "".join("<tr>" + "".join(f"<td>{cell(str(v))}</td>" for v in row) + "</tr>"
                   for row in table.itertuples(index=False))
    return f'<table class="table"><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>'


def warm_times(root=None) -> dict:
    """``book/chapter_warm_times.json``: per cached chapter its cold and warm run times (s),
    measured one after the other on the same machine (empty cache, then the cache the
    first run filled), with the calibration loop beside each; and the chapters with
    nothing to cache."""
    from .book import REPO

    path = (Path(root) if root is not None else REPO) / "book" / "chapter_warm_times.json"
    try:
        data = json.loads(path.read_text())
        chapters = {str(k): {"cold": float(v["cold"]), "warm": float(v["warm"]),
                             "cold_loop_seconds": float(v["cold_loop_seconds"]),
                             "warm_loop_seconds": float(v["warm_loop_seconds"])}
                    for k, v in data["chapters"].items()}
        return {"chapters": chapters,
                "nothing_to_cache": [str(s) for s in data["nothing_to_cache"]]}
    except FileNotFoundError:
        raise DataError("no measured warm-cache times (bench/chapter_cache_times.py writes "
                        "them)", path=path) from None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"not a warm-times file ({type(exc).__name__}: {exc})",
                        path=path) from None


def _about_minutes(seconds: float) -> str:
    return "under 1 min" if seconds < 60 else f"about {max(1, round(seconds / 60))} min"


def run_time_line(chapter: str, root=None) -> str:
    """The sentence at a chapter's top: its cold run time on 2 cores (clean-clone build,
    ``book/chapter_times.json``), and with the cache filled: the cold time times the
    warm/cold ratio measured for that chapter (:func:`warm_times`: two runs back to back),
    or "nothing to cache"
    for a chapter without a cached step; with the calibration loop of the cold
    measurement."""
    from .book import REPO, reference_times

    reference = reference_times(Path(root) if root is not None else REPO)
    if reference is None or chapter not in reference["chapters"]:
        raise DataError(f"no measured run time for chapter '{chapter}'", column=chapter)
    cold = reference["chapters"][chapter]
    warm = warm_times(root)
    if chapter in warm["chapters"]:
        row = warm["chapters"][chapter]
        if min(row.values()) <= 0:
            raise DataError(f"chapter '{chapter}': times and loops must be positive ({row})",
                            column=chapter)
        # the two runs back to back: their ratio, not a loop-scaled one (on a loaded machine
        # the loop timed beside a long run says little about the load during it)
        cache = f"{_about_minutes(cold * row['warm'] / row['cold'])} with the cache filled"
    elif chapter in warm["nothing_to_cache"]:
        cache = "nothing to cache"
    else:
        raise DataError(f"chapter '{chapter}': neither a warm time nor listed as having "
                        "nothing to cache", column=chapter)
    return (f"Run time on {reference['jobs']} cores: {_about_minutes(cold)} ({cache})"
            f" - measured on a machine whose calibration loop takes "
            f"{reference['loop_seconds']:.1f} s")


#: tag of the cell at a chapter's top that states its run time
RUN_TIME_TAG = "run-time"


def run_time_cell(chapter: str) -> dict:
    """The notebook cell (nbformat 4, input hidden) that prints :func:`run_time_line`."""
    source = (f"from IPython.display import Markdown\nfrom nmsm.workshop import run_time_line\n\n"
              f"Markdown(\"*\" + run_time_line({chapter!r}) + \"*\")")
    return {"cell_type": "code", "execution_count": None, "outputs": [],
            "metadata": {"tags": ["hide-input", RUN_TIME_TAG]},
            "source": source.splitlines(True)}


def insert_run_time_cell(path) -> bool:
    """Put :func:`run_time_cell` at the top of the chapter notebook ``path`` (after its
    title and its objectives cell), replacing a cell tagged :data:`RUN_TIME_TAG` if there
    is one: running it again changes nothing. The rest of the file is kept as it is
    (written as the chapters are: JSON, one-space indent). Returns whether it changed."""
    path = Path(path)
    try:
        text = path.read_text()
        nb = json.loads(text)
        cells = [c for c in nb["cells"]
                 if RUN_TIME_TAG not in c.get("metadata", {}).get("tags", [])]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"not a notebook ({type(exc).__name__}: {exc})", path=path) from None
    at = next((i + 1 for i, c in enumerate(cells)
               if "objectives" in c.get("metadata", {}).get("tags", [])), 1)
    cell = run_time_cell(path.stem)
    if any("id" in c for c in cells):
        cell = {"cell_type": cell["cell_type"], "execution_count": None, "id": RUN_TIME_TAG,
                **{k: v for k, v in cell.items() if k not in ("cell_type", "execution_count")}}
    cells.insert(min(at, len(cells)), cell)
    nb["cells"] = cells
    after = json.dumps(nb, indent=1, ensure_ascii=False) + "\n"
    if after == text:
        return False
    from .runtime import atomic_write

    with atomic_write(path) as fh:
        fh.write(after)
    return True
