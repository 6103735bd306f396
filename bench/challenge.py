"""Benchmark of the Grand Challenge.

Part 1, the real subject (the shipped challenge subject and its three entries): wall time
of the subject's set-up (the impaired tracking, shared by every entry), of one evaluation
(one gait prediction in this process: the reference), and of scoring the N shipped entries
plus the baseline one after another (``scheduler="serial"``) and on a 2-worker
LocalCluster, with the ratios and whether both runs give the same scores.

Part 2, the scoring machinery (nmsm.batch under nmsm.challenge): N entries, each a fixed
CPU-bound workload standing in for one evaluation, serial and on a 2-worker LocalCluster
against the same workload run in this process; reading and scoring one submission; the
start of a LocalCluster with process and thread workers.

Run: ``python bench/challenge.py [N] [--machinery]`` (part 1 about 10 minutes on 2 cores,
part 2 about a minute with N = 6; ``--machinery`` runs part 2 only).
"""
import os
import sys
import tempfile
import time
from pathlib import Path

# one BLAS thread everywhere (this process and the entries' processes inherit it), so the
# reference and the entries do the same work on one core each
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import numpy as np  # noqa: E402

from nmsm.book import calibration_loop_seconds as calibration_loop  # noqa: E402
from nmsm import batch  # noqa: E402
from nmsm.challenge import TEMPLATE, parse_submission
from nmsm.challenge.score import score  # noqa: E402

SIZE = 220


def workload(repeats=10):
    """Dense linear solves (single-threaded BLAS in the task processes)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((SIZE, SIZE)) + SIZE * np.eye(SIZE)
    x = np.ones(SIZE)
    for _ in range(repeats):
        for _ in range(50):
            x = np.linalg.solve(a, x + 1.0)
    return float(x.sum())


def entry(folder, repeats):
    value = workload(repeats)
    (Path(folder) / "value.txt").write_text(repr(value))
    return {"value": value}


def real_subject():
    """Part 1: the shipped subject, one evaluation, the shipped entries serial vs cluster."""
    import shutil

    from nmsm.challenge import prediction
    from nmsm.challenge.evaluate import score_submissions
    from nmsm.challenge.submission import read_submission
    from nmsm.challenge.subject import subject_folder

    print(f"calibration loop: {calibration_loop():.2f} s")
    entries = subject_folder() / "entries"
    names = sorted(p.stem for p in entries.glob("*.toml"))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        cache = folder / "cache"
        os.environ["NMSM_CACHE_DIR"] = str(cache)   # the entries' processes share the set-up
        t0 = time.perf_counter()
        prediction.prediction_setup(cache_folder=cache)
        t_setup = time.perf_counter() - t0
        print(f"subject set-up (impaired tracking, cached for every entry): {t_setup:.1f} s")
        sub = read_submission(entries / "exoskeleton.toml")
        times = []
        for k in range(2):    # the first also builds the model in this process
            (folder / f"one_{k}").mkdir()
            t0 = time.perf_counter()
            one = prediction.predict(folder / f"one_{k}", sub.as_dict())
            times.append(time.perf_counter() - t0)
        t_ref = times[1]
        print(f"one evaluation in this process (exoskeleton entry): first {times[0]:.1f} s, "
              f"second {t_ref:.1f} s (the reference); {one['message']}")
        runs, seconds = {}, {}
        for label, options in (("serial", dict(scheduler="serial")),
                               ("cluster", dict(n_workers=2))):
            t0 = time.perf_counter()
            runs[label] = score_submissions(entries, folder / label, show_progress=False,
                                            **options)
            seconds[label] = time.perf_counter() - t0
            shutil.rmtree(folder / label)
        n = len(names) + 1
        scores = {label: dict(zip(board.table.file, board.table.score))
                  for label, board in runs.items()}
        same = all(abs(scores["serial"][k] - scores["cluster"][k]) < 1e-6
                   for k in scores["serial"])
        print(f"{len(names)} entries ({', '.join(names)}) + baseline = {n} predictions serial: "
              f"{seconds['serial']:.1f} s = {seconds['serial'] / (n * t_ref):.2f} x {n} "
              f"reference evaluations")
        print(f"the same on a 2-worker LocalCluster: {seconds['cluster']:.1f} s = "
              f"{seconds['cluster'] / seconds['serial']:.2f} x serial; same scores (1e-6): "
              f"{same}")
        print("scores: " + ", ".join(f"{k} {v:+.2f}" for k, v in scores["serial"].items()))
    print(f"calibration loop: {calibration_loop():.2f} s")


def main(n=6):
    print(f"calibration loop: {calibration_loop():.2f} s")

    t0 = time.perf_counter()
    for _ in range(100):
        sub = parse_submission(TEMPLATE)
    t_parse = (time.perf_counter() - t0) / 100
    measures = {"step_length_asymmetry": 0.2, "stance_time_asymmetry": 0.09,
                "double_support_time_asymmetry": 0.03, "step_position_asymmetry": 0.035,
                "paretic_propulsion_asymmetry": 0.19, "cost_of_transport": 3.0}
    t0 = time.perf_counter()
    for _ in range(1000):
        score(measures, measures)
    t_score = (time.perf_counter() - t0) / 1000
    print(f"read one submission: {1e3 * t_parse:.2f} ms; score one card: "
          f"{1e6 * t_score:.1f} us ({sub.team})")

    t0 = time.perf_counter()
    workload()
    t_ref = time.perf_counter() - t0
    print(f"one evaluation in this process (reference): {t_ref:.2f} s")
    tasks = {f"entry{k}": {"repeats": 10} for k in range(n)}
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        serial = batch.run_batch(entry, tasks, Path(folder) / "serial", scheduler="serial",
                                 show_progress=False)
        t_serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        again = batch.run_batch(entry, tasks, Path(folder) / "serial", scheduler="serial",
                                show_progress=False)
        t_resume = time.perf_counter() - t0
        assert again.recomputed == []
        t0 = time.perf_counter()
        parallel = batch.run_batch(entry, tasks, Path(folder) / "cluster", n_workers=2,
                                   show_progress=False)
        t_cluster = time.perf_counter() - t0
    same = all(serial.records[k].outcome == parallel.records[k].outcome for k in tasks)
    print(f"{n} entries serial: {t_serial:.2f} s = {t_serial / (n * t_ref):.2f} x "
          f"{n} reference evaluations (per-entry overhead "
          f"{(t_serial - n * t_ref) / n:.2f} s)")
    print(f"{n} entries on a 2-worker LocalCluster (thread workers, started inside): "
          f"{t_cluster:.2f} s = {t_cluster / t_serial:.2f} x serial; same outcomes: {same}")
    print(f"rerun with every entry finished: {t_resume:.3f} s = "
          f"{t_resume / t_serial:.3f} x serial")

    from distributed import LocalCluster

    for processes in (True, False):
        t0 = time.perf_counter()
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=processes,
                          dashboard_address=None):
            t_start = time.perf_counter() - t0
        print(f"LocalCluster start, 2 {'process' if processes else 'thread'} workers: "
              f"{t_start:.2f} s = {t_start / t_ref:.2f} x one reference evaluation")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    if "--machinery" not in sys.argv:
        real_subject()
    main(int(args[0]) if args else 6)
