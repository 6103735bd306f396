"""Scoring a folder of submissions on dask.distributed, and the leaderboard.

:func:`score_submissions` reads every ``*.toml`` of a folder with the strict schema
(:func:`nmsm.challenge.submission.read_submissions`), predicts the baseline (no
intervention) and every accepted submission with the organizer's ``predictor`` through
:func:`nmsm.batch.run_batch` (each entry in its own folder ``<results>/<file stem>``, a
finished one reused, a failing or timed-out one recorded), scores each against the
baseline (:func:`nmsm.challenge.score.score`), writes each entry's ``score_card.json`` and
the leaderboard (``leaderboard.csv``, ``leaderboard.md``, ``leaderboard.png``).

The predictor is named by the organizer as ``"module:function"`` (never by a submission):
``function(folder, intervention) -> dict`` with ``intervention`` the submission's parsed
parts as plain data (:meth:`Submission.as_dict`, None for the baseline), writing only into
``folder``, returning ``{"converged": bool, "message": str, "measures": {every
MEASURES key: value}, "exoskeleton_positive_power": W/kg or None}``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .. import batch
from ..errors import SettingsError, SolverError
from ..runtime import atomic_write, write_json
from .measures import MEASURES, SYMMETRY_MEASURES
from .predictor import DEFAULT_PREDICTOR, load_predictor, predict_entry
from .score import ScoreCard, score
from .submission import SubmissionError, read_submission, read_submissions

BASELINE = "baseline"
REJECTED, FAILED, TIMEOUT = "rejected", "failed", "timeout"


def card_from_record(record: batch.TaskRecord, baseline: dict) -> ScoreCard:
    """The score card of a finished batch task (a failure scores nothing, with its reason)."""
    if record.status == "timeout":
        return ScoreCard(TIMEOUT, None, f"the evaluation {record.message}")
    if record.status != "done":
        return ScoreCard(FAILED, None, f"the evaluation failed: {record.message}")
    out = record.outcome
    return score(baseline, out["measures"] if out["converged"] else None,
                 converged=out["converged"], message=out["message"],
                 exoskeleton_positive_power=out["exoskeleton_positive_power"])


@dataclass
class Leaderboard:
    """The scored entries: ``table`` (one row per submission file, best first),
    ``cards`` {file stem: ScoreCard}, ``baseline`` measures, the batch's records."""
    table: pd.DataFrame
    cards: dict
    baseline: dict
    records: dict


def _entries(accepted, rejected, results_dir, predictor, **batch_options):
    """Predict the baseline and every accepted submission (one batch), score them:
    ``(cards, baseline measures, batch records)``; ``rejected`` gains the file names a
    results folder cannot have."""
    load_predictor(predictor)  # fail before any work
    tasks = {BASELINE: dict(predictor=predictor, intervention=None)}
    for stem, sub in list(accepted.items()):
        try:
            batch.check_task_name(stem)
        except SettingsError as exc:
            rejected[stem] = f"{sub.path}: file name rejected: {exc}"
            del accepted[stem]
            continue
        if stem == BASELINE:
            rejected[stem] = f"{sub.path}: the file name '{BASELINE}' is reserved"
            del accepted[stem]
            continue
        tasks[stem] = dict(predictor=predictor, intervention=sub.as_dict())
    run = batch.run_batch(predict_entry, tasks, results_dir, **batch_options)
    base = run.records[BASELINE]
    if base.status != "done" or not base.outcome["converged"]:
        why = base.message if base.status != "done" else base.outcome["message"]
        raise SolverError(f"the baseline prediction did not succeed ({base.status}): {why}; "
                          f"see {Path(results_dir) / BASELINE}")
    baseline = base.outcome["measures"]
    cards = {}
    for stem in sorted(set(accepted) | set(rejected)):
        if stem in rejected:
            cards[stem] = ScoreCard(REJECTED, None, rejected[stem])
            continue
        sub = accepted[stem]
        cards[stem] = card = card_from_record(run.records[stem], baseline)
        write_json(Path(results_dir) / stem / "score_card.json",
                   dict(team=sub.team, file=Path(sub.path).name, submission=sub.as_dict(),
                        **card.as_dict()))
    return cards, baseline, run.records


def evaluate_submission(path, results_dir, predictor: str = DEFAULT_PREDICTOR, *,
                        time_limit=None,
                        show_progress=True) -> ScoreCard:
    """Score one submission file against the baseline, both predicted in this process
    one after another (folders ``<results>/baseline`` and ``<results>/<file stem>``, the
    card also in ``<results>/<file stem>/score_card.json``); SubmissionError when the file
    is rejected."""
    sub = read_submission(path)
    cards, _, _ = _entries({Path(path).stem: sub}, {}, results_dir, predictor,
                           scheduler="serial", time_limit=time_limit,
                           show_progress=show_progress)
    card = cards[Path(path).stem]
    if card.status == REJECTED:
        raise SubmissionError(path, [card.reason])
    return card


def score_submissions(submissions_dir, results_dir, predictor: str = DEFAULT_PREDICTOR, *,
                      scheduler=None,
                      n_workers=2, client=None, time_limit=None,
                      show_progress=True) -> Leaderboard:
    """Score every submission in ``submissions_dir`` (see the module docstring).
    ``scheduler``/``n_workers``/``client``/``time_limit``: as :func:`nmsm.batch.run_batch`
    (``time_limit`` per entry, s). SolverError when the baseline does not converge."""
    results_dir = Path(results_dir)
    load_predictor(predictor)
    accepted, rejected = read_submissions(submissions_dir)
    cards, baseline, records = _entries(accepted, rejected, results_dir, predictor,
                                        scheduler=scheduler, n_workers=n_workers,
                                        client=client, time_limit=time_limit,
                                        show_progress=show_progress)
    rows = []
    for stem, card in cards.items():
        sub = accepted.get(stem)
        row = dict(team=sub.team if sub else "", file=f"{stem}.toml", score=card.score,
                   status=card.status, reason=card.reason)
        row.update({k: card.measures.get(k, {}).get("predicted") for k in MEASURES})
        rows.append(row)
    table = pd.DataFrame(rows, columns=["team", "file", "score", "status", "reason",
                                        *MEASURES])
    table = table.sort_values(["score", "file"], ascending=[False, True],
                              na_position="last", kind="mergesort").reset_index(drop=True)
    table.insert(0, "rank", [k + 1 if pd.notna(s) else None
                             for k, s in enumerate(table["score"])])
    board = Leaderboard(table, cards, baseline, records)
    write_leaderboard(board, results_dir)
    return board


def _markdown(table: pd.DataFrame, baseline: dict) -> str:
    cols = ["rank", "team", "file", "score", "status", *SYMMETRY_MEASURES, "cost_of_transport"]

    def cell(v):
        if v is None or (isinstance(v, float) and v != v):
            return ""
        return f"{v:.4g}" if isinstance(v, float) else str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines.append("| | baseline | | 0 | | " + " | ".join(
        cell(baseline[k]) for k in (*SYMMETRY_MEASURES, "cost_of_transport")) + " |")
    for _, row in table.iterrows():
        lines.append("| " + " | ".join(cell(row[c] if c != "rank" or pd.isna(row[c])
                                            else int(row[c])) for c in cols) + " |")
    reasons = [f"- {r.file}: {r.reason}" for r in table.itertuples() if r.reason]
    return "\n".join(lines + ([""] + reasons if reasons else [])) + "\n"


def write_leaderboard(board: Leaderboard, folder) -> Path:
    """``leaderboard.csv``, ``leaderboard.md`` and ``leaderboard.png`` (scores as bars)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    folder = Path(folder)
    with atomic_write(folder / "leaderboard.csv") as fh:
        board.table.to_csv(fh, index=False)
    with atomic_write(folder / "leaderboard.md") as fh:
        fh.write(_markdown(board.table, board.baseline))
    scored = board.table.dropna(subset=["score"])
    fig = Figure(figsize=(6, 0.4 * max(len(scored), 1) + 1.2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    labels = [t or f for t, f in zip(scored["team"], scored["file"])]
    ax.barh(labels[::-1], scored["score"].to_numpy(float)[::-1], color="tab:blue")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel("score (0 = baseline, 100 = symmetric at the baseline's cost)")
    fig.tight_layout()
    with atomic_write(folder / "leaderboard.png", "wb") as fh:
        fig.savefig(fh, format="png", dpi=100)
    return folder
