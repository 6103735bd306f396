"""nmsm.sarcoma_sweep: the psoas sweep as batch tasks on the planar knee with the study's
muscles (tests/sarcoma_toy.py). Oracles: the in-process study runner (nmsm.sarcoma.run_study)
on the same inputs; the serial run for a 2-worker LocalCluster; the batch records for resume
(nothing recomputed) and failure isolation (one case raising, the others scored)."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from nmsm import sarcoma, sarcoma_sweep as S
from nmsm.errors import SettingsError

import sarcoma_toy

SETUP = "sarcoma_toy:planar_setup"
STRENGTHS = (0.0, 0.25, 1.0)


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    return folder, S.run_sweep(folder / "serial", STRENGTHS, SETUP, scheduler="serial",
                               show_progress=False)


def test_each_case_equals_the_in_process_study(serial, tmp_path):
    _, sweep = serial
    setup = sarcoma_toy.planar_setup(tmp_path / "cache")

    def outcome(result, muscles, body_mass, belt_speed):
        return sarcoma_toy.outcomes(result, muscles, body_mass)

    study = sarcoma.run_study(setup.model, setup.data, setup.reference, setup.muscles, 70.0,
                              strengths=(0.0, 1.0), show_progress=False,
                              outcome_function=outcome)
    assert list(sweep.table.index) == [0.0, 1.0]
    for s in (0.0, 1.0):
        expected = study.table.loc[f"psoas {100 * s:.0f} %"]
        for key in ("final_time", "knee_rms", "iterations"):
            assert sweep.table.at[s, key] == pytest.approx(expected[key], rel=1e-9), (s, key)
    assert list(sweep.table["model"]) == ["planar knee"] * 2   # text outcomes kept as text
    # a weaker psoas changes the predicted gait (the cases are not copies of each other)
    assert abs(sweep.table.at[0.0, "knee_rms"] - sweep.table.at[1.0, "knee_rms"]) > 1e-6


def test_a_failing_case_is_recorded_and_the_others_are_scored(serial):
    folder, sweep = serial
    assert set(sweep.failed) == {0.25}
    assert sweep.failed[0.25].startswith("failed:") and "outcomes failed at 25 %" in \
        sweep.failed[0.25]
    table = pd.read_csv(folder / "serial" / "sweep.csv", index_col="psoas_strength")
    numbers = ["final_time", "knee_rms", "iterations"]
    np.testing.assert_allclose(table[numbers].to_numpy(float),
                               sweep.table[numbers].to_numpy(float), rtol=1e-12)


def test_a_rerun_recomputes_only_unfinished_cases(serial):
    folder, _ = serial
    again = S.run_sweep(folder / "serial", STRENGTHS, SETUP, scheduler="serial",
                        show_progress=False)
    assert all(r.reused for r in again.records.values())   # the failed one is not retried
    more = S.run_sweep(folder / "serial", (*STRENGTHS, 0.5), SETUP, scheduler="serial",
                       show_progress=False)
    assert [n for n, r in more.records.items() if not r.reused] == ["psoas_050"]
    assert list(more.table.index) == [0.0, 1.0, 0.5]
    retried = S.run_sweep(folder / "serial", STRENGTHS, SETUP, scheduler="serial",
                          retry_failed=True, show_progress=False)
    assert [n for n, r in retried.records.items() if not r.reused] == ["psoas_025"]


def test_a_two_worker_local_cluster_gives_the_serial_results(serial):
    folder, sweep = serial
    cluster = S.run_sweep(folder / "cluster", STRENGTHS, SETUP, n_workers=2,
                          show_progress=False)
    pd.testing.assert_frame_equal(cluster.table, sweep.table, rtol=1e-9)
    assert set(cluster.failed) == {0.25}


def test_setup_options_reach_every_case(serial, tmp_path):
    """``setup_options`` (here the mesh) go to the set-up in each task: the case equals
    the in-process design on the pre-surgery tracking at that mesh."""
    _, coarse = serial
    fine = S.run_sweep(tmp_path / "fine", (1.0,), SETUP, setup_options={"mesh_intervals": 8},
                       scheduler="serial", show_progress=False)
    direct = S.sweep_case(tmp_path / "direct", SETUP, 1.0, setup_options={"mesh_intervals": 8})
    assert direct["outcomes"]["knee_rms"] == pytest.approx(fine.table.at[1.0, "knee_rms"],
                                                           rel=1e-9)
    assert fine.table.at[1.0, "knee_rms"] != pytest.approx(coarse.table.at[1.0, "knee_rms"],
                                                           rel=1e-9)


def test_bad_sweeps_are_refused_before_any_work(tmp_path):
    with pytest.raises(SettingsError, match=r"finite and >= 0.*\[-0.5\]"):
        S.run_sweep(tmp_path, (0.0, -0.5), SETUP, scheduler="serial")
    with pytest.raises(SettingsError, match="closer than 0.5 %"):
        S.run_sweep(tmp_path, (0.5, 0.501), SETUP, scheduler="serial")
    with pytest.raises(SettingsError, match="'sarcoma_toy:nope' cannot be loaded"):
        S.run_sweep(tmp_path, (0.5,), "sarcoma_toy:nope", scheduler="serial")
    with pytest.raises(SettingsError, match="must be 'module:function'"):
        S.run_sweep(tmp_path, (0.5,), "sarcoma_toy", scheduler="serial")
    assert not any(tmp_path.iterdir())
    assert S.task_name(0.5) == "psoas_050" and S.task_name(1.5) == "psoas_150"
    assert S.FINE_STRENGTHS[1] == 0.1 and S.FINE_STRENGTHS[-1] == 1.5 and \
        len(S.FINE_STRENGTHS) == 16


def test_the_command_runs_a_sweep_and_reports_the_failed_case(serial, capsys):
    from nmsm import cli

    folder, sweep = serial
    code = cli.main(["sarcoma-sweep", str(folder / "serial"), "--strengths", "0,0.25,1",
                     "--setup", SETUP, "--scheduler", "serial"])
    out = capsys.readouterr().out
    assert code == 1      # one case failed
    assert "psoas 25 %: failed:" in out and "outcomes failed at 25 %" in out
    assert f"{sweep.table.at[1.0, 'knee_rms']:.6f}"[:6] in out
    assert cli.main(["sarcoma-sweep", str(folder / "x"), "--strengths", "0,half"]) != 0
    assert "--strengths must be numbers separated by commas" in capsys.readouterr().err
    assert not (folder / "x").exists()
