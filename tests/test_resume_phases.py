"""Kill and resume from the command line: ``nmsm metabolics`` with the energy-minimizing
static optimization, ``nmsm verify`` on its own and ``nmsm challenge score``, and the
sarcoma study (library only: a python driver in a child process); see
tests/test_resume.py for the procedure (an uninterrupted run, a run SIGKILLed at a random
point after its first checkpoint, the rerun: it says where it resumed, equals the
uninterrupted run, leaves no checkpoint, lock or temporary file)."""
import json
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from nmsm import cli, ocp
from nmsm.datasets import uf_subject_3
from resume_harness import (assert_clean, assert_same_results, environment,
                            kill_after_checkpoint, rerun)
from test_resume_ocp import COMMON, inputs  # noqa: F401 (the module fixture)

HERE = Path(__file__).parent
ROOT = uf_subject_3()


def test_metabolics_with_energy_static_optimization_resumes_after_a_kill(tmp_path):
    mtp = ROOT / "reference_results" / "mtp" / "MTPResultsV3"
    body = (f'model = "{ROOT / "models" / "UF_Subject_3_reduced_muscles.osim"}"\n'
            f'muscle_parameters = "{mtp / "UF_Subject_3_reduced_muscles_mtp.osimx"}"\n'
            f'muscle_analysis = "{ROOT / "preprocessed" / "MAData" / "gait_1"}"\n'
            f'inverse_dynamics = "{ROOT / "preprocessed" / "IDData" / "gait_1.sto"}"\n'
            'static_optimization = "min_energy"\nenergy_model = "B04"\nmodels = ["B04"]\n'
            "distance = 1.4\n")
    for name in ("reference", "run"):
        (tmp_path / f"{name}.toml").write_text(body + f'results_dir = "{name}"\n')
    env = environment(NMSM_CHECKPOINT_EVERY=10)
    os.environ["NMSM_CHECKPOINT_EVERY"] = "10"
    try:
        assert cli.main(["metabolics", str(tmp_path / "reference.toml")]) == 0
    finally:
        del os.environ["NMSM_CHECKPOINT_EVERY"]
    pattern = "metabolics_checkpoint.npz"
    delay = kill_after_checkpoint("metabolics", tmp_path / "run.toml", tmp_path / "run",
                                  pattern, np.random.default_rng(7), 1.0, env)
    out = rerun("metabolics", tmp_path / "run.toml", env)
    resumed = [line for line in out.splitlines() if "resuming from the checkpoint" in line]
    assert resumed, f"no resume after the kill at +{delay:.2f} s:\n{out[-2000:]}"
    done, total = map(int, resumed[0].split("after ")[1].split(" frame")[0].split(" of "))
    # 3 starts x 101 frames; a start checkpoints every 10 of its frames and when it ends
    assert total == 3 * 101 and 0 < done < total, resumed
    assert (done % 101) % 10 == 0, resumed
    assert "taking over the lock" in (tmp_path / "run" / "log.txt").read_text()
    # the frames are independent: the resumed run repeats the uninterrupted one's solves
    assert assert_same_results(tmp_path / "reference", tmp_path / "run", 1e-9, 1e-12) == 2
    a, b = (pd.read_csv(tmp_path / n / "summary.csv", index_col=0) for n in ("reference", "run"))
    np.testing.assert_allclose(b.cot_gross, a.cot_gross, rtol=1e-10)
    assert_clean(tmp_path / "run", "metabolics_checkpoint.*")


def test_verify_on_its_own_resumes_after_a_kill(inputs, tmp_path):  # noqa: F811
    for f in ("ik.sto", "grf.sto", "loads.xml"):
        (tmp_path / f).write_bytes((inputs / f).read_bytes())
    (tmp_path / "track.toml").write_text(COMMON + 'results_dir = "tracking"\n[tracking]\n'
                                         "mesh_intervals = 30\ncontact_threshold = 1.0\n")
    assert cli.main(["track", str(tmp_path / "track.toml")]) == 0
    head = COMMON + 'tracking_results = "tracking"\n'
    for name in ("reference", "run"):
        (tmp_path / f"{name}.toml").write_text(head + f'results_dir = "{name}"\n')
    assert cli.main(["verify", str(tmp_path / "reference.toml")]) == 0
    env = environment(NMSM_CHECKPOINT_EVERY=1)
    pattern = "verification_checkpoint.npz"
    delay = kill_after_checkpoint("verify", tmp_path / "run.toml", tmp_path / "run", pattern,
                                  np.random.default_rng(8), 0.02, env, attempts=5)
    out = rerun("verify", tmp_path / "run.toml", env)
    resumed = [line for line in out.splitlines() if "resuming from the checkpoint" in line]
    assert resumed and "verification" in resumed[0], \
        f"no resume after the kill at +{delay:.2f} s:\n{out[-2000:]}"
    assert "taking over the lock" in (tmp_path / "run" / "log.txt").read_text()
    assert assert_same_results(tmp_path / "reference", tmp_path / "run", 0, 1e-4,
                               relative_to_column=True) >= 2
    assert ocp.load_result(tmp_path / "run").solver["success"]
    assert_clean(tmp_path / "run", pattern)


def test_challenge_score_resumes_with_only_the_unfinished_entries(tmp_path):
    from test_challenge_score import ENTRIES, _write

    subs = _write(tmp_path / "subs", ENTRIES)
    predictor = "resume_harness:slow_toy_predictor"
    env = environment(TOY_SECONDS=0.25, PYTHONPATH=os.pathsep.join(
        [str(HERE)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))

    def argv(out):
        return [sys.executable, "-m", "nmsm.cli", "challenge", "score", str(subs),
                "--predictor", predictor, "--scheduler", "serial", "--results", str(out)]

    rerun("challenge", tmp_path / "x.toml", env, argv=argv(tmp_path / "reference"))
    out = tmp_path / "run"
    delay = kill_after_checkpoint("challenge", tmp_path / "x.toml", out, "*/task.json",
                                  np.random.default_rng(9), 0.8, env, argv=argv(out))
    finished = sorted(p.parent.name for p in out.glob("*/task.json"))
    assert 1 <= len(finished) < 5, (delay, finished)
    assert not (out / "leaderboard.csv").exists()
    text = rerun("challenge", tmp_path / "x.toml", env, argv=argv(out))
    assert f"5 tasks, {len(finished)} finished before, {5 - len(finished)} to run" in text, text
    for stem in finished:                    # a finished entry is never predicted again
        assert (out / stem / "runs.txt").read_text().count("run") == 1, stem
    want = pd.read_csv(tmp_path / "reference" / "leaderboard.csv")
    got = pd.read_csv(out / "leaderboard.csv")
    pd.testing.assert_frame_equal(got, want)
    for stem in ENTRIES:
        a, b = (json.loads((d / stem / "score_card.json").read_text())
                for d in (tmp_path / "reference", out))
        assert a["score"] == b["score"] and a["measures"] == b["measures"], stem
    assert_clean(out, "*.partial")


SARCOMA_DRIVER = """
import sys
sys.path[:0] = [{tests!r}]
from nmsm import ocp, sarcoma
from test_ocp import PLANAR, synthetic_cycle
from test_sarcoma import knee_actuation

def outcome(result, muscles, body_mass, belt_speed):   # the planar model has no feet
    return dict(final_time=result.final_time, knee_rms=float(
        (result.coordinates[:, 3] ** 2).mean() ** 0.5))

data, _ = synthetic_cycle(n=21)
act, _ = knee_actuation()
reference = ocp.track(PLANAR, data, mesh_intervals=6, contact_threshold=1.0, muscles=act,
                      show_progress=False)
study = sarcoma.run_study(PLANAR, data, reference, act, 70.0, strengths=(0.0, 1.0),
                          results_dir={out!r}, show_progress=False, outcome_function=outcome)
print("cases", sorted(study.cases), "failed", sorted(study.failed))
"""


def test_sarcoma_study_resumes_after_a_kill(tmp_path):
    """The sarcoma study has no command: ``sarcoma.run_study`` in a python driver, on the
    planar knee with the study's muscles (two psoas strengths, 6 mesh intervals)."""
    def argv(out):
        return [sys.executable, "-c", SARCOMA_DRIVER.format(tests=str(HERE), out=str(out))]

    env = environment(NMSM_CHECKPOINT_EVERY=1)
    first = rerun("sarcoma", tmp_path / "x.py", env, argv=argv(tmp_path / "reference"))
    assert "cases [0.0, 1.0] failed []" in first, first[-2000:]
    out = tmp_path / "run"
    pattern = "psoas_*/design_checkpoint.npz"
    delay = kill_after_checkpoint("sarcoma", tmp_path / "x.py", out, pattern,
                                  np.random.default_rng(10), 0.05, env, attempts=5,
                                  argv=argv(out))
    text = rerun("sarcoma", tmp_path / "x.py", env, argv=argv(out))
    resumed = [line for line in text.splitlines() if "resuming from the checkpoint" in line]
    assert resumed and "design" in resumed[0], \
        f"no resume after the kill at +{delay:.2f} s:\n{text[-2000:]}"
    assert assert_same_results(tmp_path / "reference", out, 0, 1e-4,
                               relative_to_column=True) >= 4
    # the outcomes (not the solver's iteration count or final violation, which a resumed
    # solve changes) equal the uninterrupted run's
    a, b = (pd.read_csv(d / "outcomes.csv", index_col=0)[["final_time", "knee_rms"]]
            for d in (tmp_path / "reference", out))
    assert list(a.index) == list(b.index) == ["pre-surgery", "psoas 0 %", "psoas 100 %"]
    np.testing.assert_allclose(b.to_numpy(float), a.to_numpy(float), rtol=1e-4, atol=1e-6)
    assert_clean(out, "*_checkpoint.*")
