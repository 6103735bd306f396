"""The course's exercises: the shipped answers are what the reference solutions compute,
every solution passes its own check, typical mistakes get their hints, malformed answers
get a message (never an exception), and the chapters hold the exercise cells."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from nmsm import exercises
from nmsm.errors import DataError
from nmsm.exercise_checks import Result

ROOT = Path(__file__).resolve().parents[1]
CATALOG = exercises.catalog()
IDS = list(CATALOG)
NUMBERS = [i for i in IDS if CATALOG[i].kind == "number"]
STORED = exercises.load_answers()["exercises"]


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """The answers regenerated now (the command's function, into a temporary file)."""
    path = exercises.regenerate(tmp_path_factory.mktemp("answers") / "answers.json",
                                show_progress=False)
    return exercises.load_answers(path)["exercises"]


def test_the_course_has_enough_exercises_in_every_chapter():
    per_chapter = {c: len(exercises.exercise_ids(c)) for c in range(1, 11)}
    assert all(2 <= n <= 4 for n in per_chapter.values()), per_chapter
    assert len(IDS) >= 25
    kinds = {CATALOG[i].kind for i in IDS}
    assert kinds == {"number", "choice", "series"}


def test_the_shipped_answers_are_what_the_reference_solutions_compute(fresh):
    assert exercises.differences(STORED, fresh) == []
    # and the comparison does see a changed answer
    changed = {k: dict(v) for k, v in fresh.items()}
    changed["ch1.lowpass-cutoff"]["expected"] *= 1.01
    assert exercises.differences(STORED, changed) == [
        f"ch1.lowpass-cutoff: expected stored {STORED['ch1.lowpass-cutoff']['expected']:.6g}, "
        f"computed {changed['ch1.lowpass-cutoff']['expected']:.6g}"]


def test_some_answers_against_their_formulas():
    """Analytical oracles for a few reference solutions."""
    from nmsm import io
    from nmsm.datasets import uf_subject_3

    grf = io.read_storage(uf_subject_3() / "preprocessed" / "GRFData" / "gait_1.sto")
    tf = grf.index[-1] - grf.index[0]
    assert STORED["ch1.lowpass-cutoff"]["expected"] == pytest.approx(6.0 / tf, rel=1e-9)
    # 4th-order Butterworth, forward-backward: |H|^2 = 1 / (1 + (f / fc)^8) at 2 fc (the
    # digital filter at 1000 Hz is within 1 % of the analog one this far below Nyquist)
    assert STORED["ch1.filtfilt-gain"]["expected"] == pytest.approx(1 / (1 + 2.0 ** 8), rel=0.01)
    assert STORED["ch6.mesh-interval"]["expected"] == pytest.approx(
        STORED["ch6.mesh-interval"]["alternatives"]["40 intervals"] * 40 / 60)
    # m = F / sigma * rho * l_opt scales with 1 / sigma: 0.6 MPa -> 0.25 MPa is x 2.4
    mass = STORED["ch8.muscle-mass"]
    assert mass["expected"] == pytest.approx(2.4 * mass["alternatives"]["0.6 MPa"], rel=1e-9)
    # discrete first-order activation from 0: about tau ln 2 to reach 0.5 (+- the 1 ms step)
    assert STORED["ch3.activation-time"]["expected"] == pytest.approx(1000 * 0.030 * math.log(2), abs=1.5)
    # the force ratio behind "twice the stiffness" is 2 away from the smoothing's knee
    assert STORED["ch4.doubling"]["values"]["b"] == pytest.approx(2.0, abs=0.005)


@pytest.mark.parametrize("eid", IDS)
def test_every_solution_passes_its_own_check(eid, fresh):
    result = exercises.check(eid, fresh[eid]["expected"])
    assert result and result.status == "correct", result


@pytest.mark.parametrize("eid,name", [(i, m.name) for i in IDS for m in CATALOG[i].mistakes])
def test_a_typical_mistake_gets_its_hint(eid, name):
    mistake = next(m for m in CATALOG[eid].mistakes if m.name == name)
    result = exercises.check(eid, mistake.wrong_answer(STORED[eid]))
    assert not result and result.status == "wrong"
    assert result.mistake == name and result.message == mistake.hint


@pytest.mark.parametrize("eid", NUMBERS)
def test_off_by_20_percent_and_the_wrong_sign_are_named(eid):
    expected = STORED[eid]["expected"]
    declared = {m.name for m in CATALOG[eid].mistakes}
    high = exercises.check(eid, 1.2 * expected)
    assert not high and high.mistake == "close" and "+20 %" in high.message
    low = exercises.check(eid, 0.8 * expected)
    assert not low and low.mistake in ("close",) + tuple(declared) and low.status == "wrong"
    flipped = exercises.check(eid, -expected)
    assert not flipped and flipped.mistake == "sign"


@pytest.mark.parametrize("eid", IDS)
def test_malformed_answers_get_a_message(eid):
    kind = CATALOG[eid].kind
    bad = {"number": ["twelve", "12.5", float("nan"), [1.0, 2.0, 3.0], {"a": 1}, True],
           "series": ["a curve", [1.0, 2.0], np.full(len(np.atleast_1d(STORED[eid]["expected"])), np.nan),
                      np.zeros((3, 4)), object()],
           "choice": [3, 0.5, "z", ["a"], None]}[kind]
    for answer in bad:
        result = exercises.check(eid, answer)
        assert isinstance(result, Result) and not result
        expected_status = "unanswered" if answer is None else "malformed"
        assert result.status == expected_status, (answer, result)
        assert len(result.message) > 20
    unanswered = exercises.check(eid, None)
    assert unanswered.status == "unanswered" and "not answered yet" in str(unanswered)


def test_specific_messages():
    assert "drop the quotes" in exercises.check("ch2.free-ankle", "2.3").message
    assert "NaN" in exercises.check("ch2.free-ankle", float("nan")).message
    assert "single number" in exercises.check("ch2.free-ankle", np.ones(4)).message
    assert "101 values" in exercises.check("ch1.envelope-plot", np.ones(50)).message
    unknown = exercises.check("ch2.free-ankel", 1.0)
    assert unknown.status == "malformed" and "ch2.free-ankle" in unknown.message
    choice = exercises.check("ch6.largest-residual", "(B)")      # letters in any case
    assert choice.status in ("correct", "wrong") and choice.mistake in ("", "choice")
    wrong = next(k for k in CATALOG["ch6.largest-residual"].options
                 if k != STORED["ch6.largest-residual"]["expected"])
    text = exercises.check("ch6.largest-residual", wrong).message
    assert f"({wrong}) gives" in text and "N" in text


def test_a_plot_is_checked_by_its_data():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    assert exercises.check("ch5.vaf-plot", ax).status == "malformed"      # nothing plotted
    ax.plot(range(1, 7), STORED["ch5.vaf-plot"]["expected"])
    assert exercises.check("ch5.vaf-plot", ax)
    line, = ax.plot(range(1, 7), np.array(STORED["ch5.vaf-plot"]["expected"]) / 100)
    assert exercises.check("ch5.vaf-plot", line).mistake == "fraction"
    plt.close(fig)


def test_results_show_in_a_notebook():
    good = exercises.check("ch8.muscle-mass", STORED["ch8.muscle-mass"]["expected"])
    assert bool(good) and "correct" in good._repr_html_() and "kg" in str(good)
    bad = exercises.check("ch8.muscle-mass", 1000 * STORED["ch8.muscle-mass"]["expected"])
    assert not bad and "grams" in bad._repr_html_()


def test_solution_shows_the_code_and_the_stored_answer():
    s = exercises.solution("ch7.threshold-strength")
    assert "def ch7_threshold_strength" in s.code and "def _ankle_capacity" in s.code
    assert s.answer.startswith(f"{STORED['ch7.threshold-strength']['expected']:.6g}")
    assert "<pre>" in s._repr_html_()
    choice = exercises.solution("ch9.largest-flexor")
    assert choice.answer.startswith(f"({STORED['ch9.largest-flexor']['expected']})")


def test_a_broken_answers_file_is_named(tmp_path):
    bad = tmp_path / "answers.json"
    bad.write_text("{not json")
    with pytest.raises(DataError, match="answers.json"):
        exercises.load_answers(bad)
    bad.write_text(json.dumps({"version": 99, "exercises": {}}))
    with pytest.raises(DataError, match="version 99"):
        exercises.load_answers(bad)
    with pytest.raises(DataError, match="missing"):
        exercises.load_answers(tmp_path / "none.json")


def test_the_command_lists_and_refuses(capsys):
    assert exercises.cli_main(["--list"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == len(IDS) and out[0].startswith(IDS[0])
    assert exercises.cli_main([]) == 2
    assert exercises.cli_main(["--student", "/tmp/x", "--notebooks", "/nonexistent"]) == 1
    assert "no chapter notebooks" in capsys.readouterr().err


# ------------------------------------------------------------------ the chapters
def _cells(path):
    return json.loads(path.read_text())["cells"]


def _tags(cell):
    return cell.get("metadata", {}).get("tags", [])


CHAPTERS = sorted([*(ROOT / "notebooks").glob("0[1-9]_*.ipynb"),
                   *(ROOT / "notebooks").glob("1[0-9]_*.ipynb")])


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.stem)
def test_each_chapter_has_objectives_exercises_and_a_summary(path):
    chapter = int(path.name[:2])
    cells = _cells(path)
    assert "objectives" in _tags(cells[1]) and "In this chapter you will" in "".join(cells[1]["source"])
    assert "summary" in _tags(cells[-1]) and "You can now" in "".join(cells[-1]["source"])
    course = [c for c in cells if "exercise" in _tags(c)]
    first = cells.index(course[0])
    assert all("exercise" in _tags(c) for c in cells[first:-1]), "exercise cells at the end"
    code = "\n".join("".join(c["source"]) for c in course if c["cell_type"] == "code")
    checked = {line.split('"')[1] for line in code.splitlines() if "exercises.check(" in line}
    assert checked == set(exercises.exercise_ids(chapter))
    solutions = [c for c in course if "solution" in _tags(c)]
    assert len(solutions) == len(checked) and all("hide-cell" in _tags(c) for c in solutions)
    # the placeholders answer "not answered yet": every learner cell sets answer = None
    learner = [c for c in course if c["cell_type"] == "code" and "answer = None" in "".join(c["source"])]
    assert len(learner) == len(checked)


def test_student_notebooks_have_no_solutions(tmp_path):
    written = exercises.student_notebooks(tmp_path)
    assert len(written) == len(list((ROOT / "notebooks").glob("*.ipynb")))
    for path in written:
        original = _cells(ROOT / "notebooks" / path.name)
        cells = _cells(path)
        assert not any("solution" in _tags(c) for c in cells)
        assert len(cells) == len(original) - sum("solution" in _tags(c) for c in original)
    assert exercises.cli_main(["--student", str(tmp_path / "cli")]) == 0


# ------------------------------------------------------------------ the workshop page
def test_a_session_is_introduction_run_exercises_and_discussion():
    from nmsm import workshop as w

    rows = w.day_schedule(["01_a", "05_b"], {"01_a": 601.0, "05_b": 60.0})
    n1, n5 = len(exercises.exercise_ids(1)), len(exercises.exercise_ids(5))
    first = w.INTRODUCTION_MINUTES + 11 + w.EXERCISE_MINUTES * n1 + w.DISCUSSION_MINUTES
    assert (rows[0].start, rows[0].end) == (w.DAY_START, w._clock(w._minutes(w.DAY_START) + first))
    assert rows[0].exercises == n1 and rows[-1].exercises == n5
    with pytest.raises(DataError, match="09_c"):
        w.day_schedule(["09_c"], {})


@pytest.mark.parametrize("days", ["one_day", "two_days"])
def test_the_schedules_follow_the_measured_times(days):
    from nmsm import workshop as w

    table = getattr(w, days)()
    run = w.chapter_run_seconds()
    planned = w.ONE_DAY if days == "one_day" else sum(w.TWO_DAYS, ())
    titles = w.chapter_titles()
    chapters = table[table.chapter != ""]
    assert list(chapters.chapter) == [titles[c] for c in planned]
    assert list(chapters["run time (s)"]) == [round(run[c]) for c in planned]
    for day, rows in table.groupby("day"):
        starts = [w._minutes(t) for t in rows.start]
        ends = [w._minutes(t) for t in rows.end]
        assert starts == sorted(starts) and all(a == b for a, b in zip(ends, starts[1:]))
        assert (rows.session == "lunch").sum() <= 1
        block = 0
        for s, e, what in zip(starts, ends, rows.session):
            block = 0 if what in ("coffee", "lunch") else block + (e - s)
            assert block <= max(w.BLOCK_MINUTES, e - s)


def test_the_objectives_come_from_the_chapters():
    from nmsm import workshop as w

    table = w.objectives()
    tagged = [p for p in sorted((ROOT / "notebooks").glob("*.ipynb"))
              if any("objectives" in c["metadata"].get("tags", [])
                     for c in json.loads(p.read_text())["cells"])]
    assert len(tagged) >= 10      # chapters 1-10 state their objectives
    assert table.chapter.nunique() == len(tagged)
    assert table.groupby("chapter").size().between(3, 5).all()
    assert len(w.exercise_table()) == len(IDS)
    assert w.glossary().symbol.str.startswith("$").all()


def test_the_rejection_candidates_are_the_ones_the_chapter_shows():
    """Exercise 10.3's text shows the three interventions the reference solution parses."""
    from nmsm.exercise_solutions import REJECTION_CANDIDATES

    cells = _cells(ROOT / "notebooks" / "10_grand_challenge.ipynb")
    text = next("".join(c["source"]) for c in cells if "### Exercise 10.3" in "".join(c["source"]))
    for letter, body in REJECTION_CANDIDATES.items():
        assert f"({letter}) " in text and f"```toml\n{body}```" in text, letter
