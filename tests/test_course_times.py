"""Run times at the chapters' tops (cold and warm cache, from the measured files), the cell
that states them, and the cache of a live session (``nmsm lab``)."""
import json
import shutil
from pathlib import Path

import pytest

from nmsm import lab, workshop
from nmsm.errors import DataError

ROOT = Path(__file__).resolve().parent.parent
CHAPTERS = sorted((ROOT / "notebooks").glob("[0-9][0-9]*_*.ipynb"))


def _times(root, cold: dict, warm: dict, nothing=()):
    (root / "book").mkdir(parents=True, exist_ok=True)
    (root / "book" / "chapter_times.json").write_text(json.dumps(
        {"loop_seconds": 1.5, "jobs": 2, "render_seconds": 1.0, "chapters": cold}))
    (root / "book" / "chapter_warm_times.json").write_text(json.dumps(
        {"nothing_to_cache": list(nothing), "chapters": {
            k: {"cold": c, "warm": w, "cold_loop_seconds": 3.0, "warm_loop_seconds": 3.0}
            for k, (c, w) in warm.items()}}))
    return root


def test_run_time_line_scales_the_clean_build_time_by_the_measured_warm_ratio(tmp_path):
    root = _times(tmp_path, {"06_x": 300.0, "01_y": 40.0, "02_z": 100.0},
                  {"06_x": (600.0, 360.0)}, nothing=["01_y"])
    # 300 s cold; warm/cold measured back to back on a slower machine: 360/600 = 0.6 -> 180 s
    assert workshop.run_time_line("06_x", root) == (
        "Run time on 2 cores: about 5 min (about 3 min with the cache filled) - measured on "
        "a machine whose calibration loop takes 1.5 s")
    assert workshop.run_time_line("01_y", root) == (
        "Run time on 2 cores: under 1 min (nothing to cache) - measured on a machine whose "
        "calibration loop takes 1.5 s")
    with pytest.raises(DataError, match="02_z.*neither a warm time nor"):
        workshop.run_time_line("02_z", root)
    with pytest.raises(DataError, match="no measured run time for chapter '03_w'"):
        workshop.run_time_line("03_w", root)


def test_a_malformed_warm_times_file_is_named(tmp_path):
    root = _times(tmp_path, {"06_x": 300.0}, {"06_x": (600.0, 360.0)})
    path = root / "book" / "chapter_warm_times.json"
    path.write_text('{"chapters": {"06_x": {"cold": "fast"}}, "nothing_to_cache": []}')
    with pytest.raises(DataError, match="chapter_warm_times.json.*not a warm-times file"):
        workshop.run_time_line("06_x", root)
    path.unlink()
    with pytest.raises(DataError, match="chapter_warm_times.json.*no measured warm-cache"):
        workshop.run_time_line("06_x", root)


def test_every_chapter_of_the_book_has_its_run_time_line():
    warm = workshop.warm_times()
    for path in CHAPTERS:
        line = workshop.run_time_line(path.stem)
        assert line.startswith("Run time on 2 cores: ")
        cached = path.stem in warm["chapters"]
        assert ("with the cache filled" in line) == cached
        assert ("nothing to cache" in line) == (not cached)
        if cached:   # the cache saves time where there is something to cache
            row = warm["chapters"][path.stem]
            assert row["warm"] < row["cold"]


def _without_run_time_cell(path, copy):
    """``path`` written to ``copy`` without its run-time cell; the chapter's cells left."""
    notebook = json.loads(path.read_text())
    tagged = [c for c in notebook["cells"]
              if workshop.RUN_TIME_TAG in c["metadata"].get("tags", [])]
    assert len(tagged) == 1, f"{path.name}: {len(tagged)} run-time cells, expected one"
    notebook["cells"] = [c for c in notebook["cells"] if c is not tagged[0]]
    copy.write_text(json.dumps(notebook, indent=1, ensure_ascii=False) + "\n")
    return notebook["cells"]


def test_the_run_time_cell_goes_to_the_top_once(tmp_path):
    for path in CHAPTERS:
        copy = tmp_path / path.name
        original = _without_run_time_cell(path, copy)   # each chapter has exactly one
        assert workshop.insert_run_time_cell(copy) is True
        assert workshop.insert_run_time_cell(copy) is False      # a rerun changes nothing
        cells = json.loads(copy.read_text())["cells"]
        tagged = [i for i, c in enumerate(cells)
                  if workshop.RUN_TIME_TAG in c["metadata"].get("tags", [])]
        assert len(tagged) == 1
        objectives = [i for i, c in enumerate(cells)
                      if "objectives" in c["metadata"].get("tags", [])]
        assert tagged[0] == (objectives[0] + 1 if objectives else 1)
        cell = cells[tagged[0]]
        assert "hide-input" in cell["metadata"]["tags"] and cell["outputs"] == []
        # the rest of the notebook is unchanged, and the cell is the chapter's own
        assert cells[:tagged[0]] + cells[tagged[0] + 1:] == original
        assert cell == [c for c in json.loads(path.read_text())["cells"]
                        if workshop.RUN_TIME_TAG in c["metadata"].get("tags", [])][0]
        # the cell runs and shows the chapter's line
        namespace = {}
        exec("".join(cell["source"]).replace("Markdown(", "shown = ("), namespace)
        assert namespace["shown"] == f"*{workshop.run_time_line(path.stem)}*"


def test_a_notebook_that_is_not_one_is_named(tmp_path):
    bad = tmp_path / "05_bad.ipynb"
    bad.write_text("{not json")
    with pytest.raises(DataError, match="05_bad.ipynb.*not a notebook"):
        workshop.insert_run_time_cell(bad)


def test_a_live_session_caches_by_default(tmp_path, monkeypatch):
    monkeypatch.delenv("NMSM_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert lab.lab_environment()["NMSM_CACHE_DIR"] == str(tmp_path / "xdg" / "nmsm")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert lab.user_cache_folder() == tmp_path / ".cache" / "nmsm"
    # a folder chosen by the learner, or caching turned off (empty), is kept
    assert lab.lab_environment({"NMSM_CACHE_DIR": "/data/c"})["NMSM_CACHE_DIR"] == "/data/c"
    assert lab.lab_environment({"NMSM_CACHE_DIR": ""})["NMSM_CACHE_DIR"] == ""
    # `nmsm lab` starts JupyterLab (and so its kernels) with that environment
    seen = {}
    monkeypatch.setattr(lab.subprocess, "call", lambda cmd, env=None: seen.update(env=env) or 0)
    assert lab.cli_main([str(tmp_path), "--no-browser"]) == 0
    assert seen["env"]["NMSM_CACHE_DIR"] == str(tmp_path / ".cache" / "nmsm")
