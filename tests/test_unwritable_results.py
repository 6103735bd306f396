"""Read-only and full results locations, for real: ``nmsm metabolics`` (given activations,
a few seconds) in a child process

- without the power to override file permissions (we run as root, for whom chmod has no
  effect; ``setpriv`` drops CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH from the child, which
  then obeys the owner bits like any user: the interpreter lives under root's private
  /root, so a child as the user nobody could not even start) on a results folder it
  cannot write, and under a folder it cannot create one in: a DataError naming the folder
  before any work, nothing written;
- with a file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored: writes past it fail with EFBIG,
  as on a full disk): a DataError at the first output file that does not fit, naming it,
  and no half-written output (no temporary file, no result.json).
Skipped only when not root, not Linux, or without setpriv."""
import os
import resource
import shutil
import signal
import subprocess
import sys

import pytest

from nmsm import runtime
from nmsm.datasets import uf_subject_3
from nmsm.errors import DataError

ROOT = uf_subject_3()
MTP = ROOT / "reference_results" / "mtp" / "MTPResultsV3"
needs_root = pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0
                                or shutil.which("setpriv") is None,
                                reason="needs root on Linux with setpriv")
#: the child obeys file permissions (root without its permission-override capabilities)
NO_OVERRIDE = ["setpriv", "--bounding-set=-dac_override,-dac_read_search",
               "--inh-caps=-dac_override,-dac_read_search", "--"]


def _settings(folder, results_dir):
    path = folder / "metabolics.toml"
    path.write_text(
        f'model = "{ROOT / "models" / "UF_Subject_3_reduced_muscles.osim"}"\n'
        f'muscle_parameters = "{MTP / "UF_Subject_3_reduced_muscles_mtp.osimx"}"\n'
        f'muscle_analysis = "{ROOT / "preprocessed" / "MAData" / "gait_1"}"\n'
        f'activations = "{MTP / "muscleActivations" / "gait_1_muscleActivations.sto"}"\n'
        f'distance = 1.4\nresults_dir = "{results_dir}"\n')
    return path


def _run(settings, preexec=None, prefix=()):
    env = dict(os.environ, NMSM_NO_PROGRESS="1", PYTHONDONTWRITEBYTECODE="1")
    return subprocess.run([*prefix, sys.executable, "-m", "nmsm.cli", "metabolics",
                           str(settings)], cwd=settings.parent, env=env, capture_output=True,
                          text=True, timeout=300, preexec_fn=preexec)


def _error_line(proc):
    lines = [line for line in (proc.stderr + proc.stdout).splitlines() if "cannot" in line]
    return lines[-1] if lines else ""


def test_the_child_really_obeys_permissions(tmp_path):
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("needs root with setpriv")
    (tmp_path / "ro").mkdir(mode=0o555)
    probe = subprocess.run([*NO_OVERRIDE, sys.executable, "-c",
                            f"open({str(tmp_path / 'ro' / 'x')!r}, 'w')"],
                           capture_output=True, text=True)
    assert probe.returncode == 1 and "PermissionError" in probe.stderr, probe.stderr
    assert subprocess.run([sys.executable, "-c", f"open({str(tmp_path / 'ro' / 'x')!r}, 'w')"]
                          ).returncode == 0          # root with its capabilities ignores 0555


@needs_root
def test_a_results_folder_the_user_cannot_write_is_refused_before_work(tmp_path):
    results = tmp_path / "results"
    results.mkdir(mode=0o555)
    proc = _run(_settings(tmp_path, "results"), prefix=NO_OVERRIDE)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    line = _error_line(proc)
    assert f"{results}: cannot write to the results folder (Permission denied)" in line, \
        proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert "muscles (" not in proc.stderr   # no work started (its first line after the inputs)
    assert list(results.iterdir()) == []


@needs_root
def test_a_results_folder_that_cannot_be_created_is_refused(tmp_path):
    parent = tmp_path / "readonly"
    parent.mkdir(mode=0o555)
    proc = _run(_settings(tmp_path, "readonly/new/results"), prefix=NO_OVERRIDE)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert (f"{parent / 'new' / 'results'}: cannot create the results folder "
            "(Permission denied)") in _error_line(proc), proc.stderr[-2000:]
    assert list(parent.iterdir()) == []


LIMIT = 8000   # bytes: the lock and the log fit, activations.sto (~19 kB) does not


def _full_disk():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT, LIMIT))


@needs_root
def test_a_full_disk_fails_at_the_first_write_naming_the_file(tmp_path):
    proc = _run(_settings(tmp_path, "results"), _full_disk)
    results = tmp_path / "results"
    assert proc.returncode == 1, proc.stdout + proc.stderr
    line = _error_line(proc)
    assert f"{results / 'activations.sto'}: cannot write this file (File too large)" in line, \
        proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    left = sorted(p.name for p in results.iterdir())
    assert left == ["log.txt"], left                 # no temporary, partial or result file
    assert "muscles (" in (results / "log.txt").read_text()
    # the same run without the limit writes everything
    ok = _run(_settings(tmp_path, "results"))
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert (results / "result.json").is_file() and (results / "activations.sto").stat().st_size \
        > LIMIT


def test_atomic_write_names_the_file_on_a_refused_write(tmp_path, monkeypatch):
    import errno

    target = tmp_path / "out.sto"
    target.write_text("old\n")

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(DataError, match=r"out\.sto: cannot write this file \(No space left"):
        with runtime.atomic_write(target) as fh:
            Full(fh).write("new\n")
    assert target.read_text() == "old\n" and sorted(os.listdir(tmp_path)) == ["out.sto"]
    with pytest.raises(ValueError, match="a bug"):       # other errors pass unchanged
        with runtime.atomic_write(target) as fh:
            raise ValueError("a bug")
    assert sorted(os.listdir(tmp_path)) == ["out.sto"]
