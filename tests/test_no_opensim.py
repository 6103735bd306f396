"""nmsm without OpenSim in its own environment (a Mac, where PyPI has no opensim wheel).

A ``sitecustomize`` on PYTHONPATH installs a meta-path blocker that makes ``import opensim``
fail in this environment's interpreter (and only there: the second environment of
tests/test_doctor.py keeps its opensim). In child processes so blocked: the first worker
call and ``nmsm doctor`` say what to install and name NMSM_OPENSIM_PYTHON; test files that
need no OpenSim pass; with NMSM_OPENSIM_PYTHON pointing to an environment that has only
opensim and numpy, worker-using tests pass too. The pyproject requirement on opensim
carries a marker that leaves it out on macOS."""
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from test_doctor import _environment

ROOT = Path(__file__).resolve().parent.parent

BLOCKER = f"""
import sys

if sys.prefix == {sys.prefix!r}:        # only this environment has no OpenSim
    class _NoOpenSim:
        def find_spec(self, name, path=None, target=None):
            if name == "opensim" or name.startswith("opensim."):
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None

    sys.meta_path.insert(0, _NoOpenSim())
"""


@pytest.fixture(scope="module")
def blocked(tmp_path_factory):
    """Environment variables of a child process in which ``import opensim`` fails."""
    folder = tmp_path_factory.mktemp("no_opensim")
    (folder / "sitecustomize.py").write_text(BLOCKER)
    env = {k: v for k, v in os.environ.items() if k != "NMSM_OPENSIM_PYTHON"}
    env["PYTHONPATH"] = os.pathsep.join([str(folder), str(ROOT)])
    env["NMSM_NO_PROGRESS"] = "1"
    return env


def _python(code, env, **kw):
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300, **kw)


def test_the_blocker_blocks_only_opensim(blocked):
    proc = _python("import casadi, numpy, nmsm.ipopt\ntry:\n    import opensim\n"
                   "except ModuleNotFoundError as e:\n    print('blocked:', e)", blocked)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "blocked: No module named 'opensim'"


def test_the_first_worker_call_says_what_to_install(blocked):
    proc = _python("from nmsm import opensim_bridge\nopensim_bridge.call('version')", blocked)
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("nmsm.errors.OpenSimError: OpenSim is not installed for the "
                           f"worker's interpreter {sys.executable}"), proc.stderr[-2000:]
    assert "NMSM_OPENSIM_PYTHON" in last and "conda" in last and "pip install opensim" in last
    doctor = subprocess.run([sys.executable, "-m", "nmsm.cli", "doctor"], cwd=ROOT, env=blocked,
                            capture_output=True, text=True, timeout=300)
    assert doctor.returncode == 1, doctor.stdout
    failed = [line for line in doctor.stdout.splitlines() if line.startswith("FAIL")]
    assert len(failed) == 1 and "opensim worker" in failed[0] and \
        "NMSM_OPENSIM_PYTHON" in failed[0], doctor.stdout
    assert any(line.startswith("ok") and "ipopt:" in line for line in doctor.stdout.splitlines())
    assert (f"OpenSim worker interpreter: {sys.executable} (this interpreter; "
            "NMSM_OPENSIM_PYTHON not set)") in doctor.stdout


#: Test files that need no OpenSim worker (numerics, settings, files, IPOPT).
NO_WORKER = ["tests/test_errors.py", "tests/test_ipopt.py", "tests/test_stats.py",
             "tests/test_lock.py"]


def test_the_tests_that_need_no_opensim_pass_without_it(blocked):
    files = [f for f in NO_WORKER if (ROOT / f).is_file()]
    assert len(files) == len(NO_WORKER), files
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n0", "-p", "no:cacheprovider",
                           *files], cwd=ROOT, env=blocked, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:]
    summary = proc.stdout.strip().splitlines()[-1]
    assert " passed" in summary and "failed" not in summary and "error" not in summary, summary


def test_worker_tests_pass_with_opensim_from_another_environment(blocked, tmp_path):
    python = _environment(tmp_path / "osim_env", ["numpy", "opensim"])
    env = dict(blocked, NMSM_OPENSIM_PYTHON=str(python))
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n0", "-p", "no:cacheprovider",
                           "tests/test_foundation.py", "-k",
                           "worker_keeps or model_names or moment_arm"], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "3 passed" in proc.stdout, proc.stdout[-3000:]
    doctor = subprocess.run([sys.executable, "-m", "nmsm.cli", "doctor"], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=300)
    assert doctor.returncode == 0, doctor.stdout
    assert f"in the worker ({python})" in doctor.stdout
    assert f"OpenSim worker interpreter: {python} (NMSM_OPENSIM_PYTHON)" in doctor.stdout


def test_pip_leaves_opensim_out_on_macos_only():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (osim,) = [Requirement(d) for d in deps if Requirement(d).name == "opensim"]
    assert osim.marker is not None
    for platform, wanted in (("darwin", False), ("linux", True), ("win32", True)):
        assert osim.marker.evaluate({"sys_platform": platform}) is wanted, platform
