"""nmsm.console.console_to: C-level writes to file descriptor 1 (what IPOPT and OpenSim
do) land in the file; descriptor 1 and the working folder come back,
also after an exception."""
from __future__ import annotations

import os

import pytest

from nmsm.console import console_to


def _fd1_target():
    return os.fstat(1).st_ino, os.fstat(1).st_dev


def test_c_level_output_goes_to_the_file_and_comes_back(tmp_path):
    before, cwd = _fd1_target(), os.getcwd()
    log = tmp_path / "solver.log"
    work = tmp_path / "work"
    work.mkdir()
    with console_to(log, working_folder=work):
        os.write(1, b"iter 0 objective 1.5e-03\n")
        os.write(1, b"iter 1 objective 1.2e-03\n")
        assert os.getcwd() == str(work)
        assert _fd1_target() == (os.stat(log).st_ino, os.stat(log).st_dev)
    assert log.read_text() == "iter 0 objective 1.5e-03\niter 1 objective 1.2e-03\n"
    assert _fd1_target() == before
    assert os.getcwd() == cwd


def test_restored_after_an_exception(tmp_path):
    before, cwd = _fd1_target(), os.getcwd()
    with pytest.raises(RuntimeError, match="solver failed"):
        with console_to(tmp_path / "a.log", working_folder=tmp_path):
            os.write(1, b"partial\n")
            raise RuntimeError("solver failed")
    assert (tmp_path / "a.log").read_text() == "partial\n"
    assert _fd1_target() == before
    assert os.getcwd() == cwd


IPOPT_LOG = """\
This is Ipopt version 3.14.11, running with linear solver MUMPS 5.4.1.

iter    objective    inf_pr   inf_du lg(mu)  ||d||  lg(rg) alpha_du alpha_pr  ls
   0  1.5073622e-03 3.92e+02 5.21e-03   0.0 0.00e+00    -  0.00e+00 0.00e+00   0
   1  1.0564108e+02 1.66e+01 2.83e+01  -0.2 6.60e-01    -  9.92e-01 1.00e+00h  1
   2r 4.7833502e+01 3.00e+00 2.51e+01  -1.0 3.42e-01   2.0 9.96e-01 5.00e-01f  2
Number of Iterations....: 2
/jointset/hip_r/hip_flexion_r/value        4.71e-15       1.54e-15       0.555000
"""


def test_ipopt_iterations_reads_the_iteration_lines(tmp_path):
    from nmsm.console import ipopt_iterations

    log = tmp_path / "ipopt.log"
    log.write_text(IPOPT_LOG)
    rows = ipopt_iterations(log)
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    assert [r["restoration"] for r in rows] == [False, False, True]
    assert rows[1]["objective"] == pytest.approx(105.64108)
    assert [r["inf_pr"] for r in rows] == [392.0, 16.6, 3.0]
    assert [r["inf_du"] for r in rows] == [5.21e-3, 28.3, 25.1]
    assert [r["alpha_pr"] for r in rows] == [0.0, 1.0, 0.5]
    assert rows[2]["lg_mu"] == -1.0
    log.write_text("no iterations printed at print level 0\n")
    assert ipopt_iterations(log) == []


def test_python_stdout_lands_in_the_file_by_whole_lines(tmp_path, monkeypatch):
    """CasADi's plugins print through ``sys.stdout``, which in a Jupyter kernel is not fd 1:
    it is redirected too, and line buffering keeps C and Python lines whole and in order."""
    import io
    import sys

    kernel_stdout = io.StringIO()              # a kernel's stdout: not file descriptor 1
    monkeypatch.setattr(sys, "stdout", kernel_stdout)
    log = tmp_path / "plugin.log"
    with console_to(log):
        print("qpOASES notice")
        os.write(1, b"C line\n")
        print("python line")
    assert sys.stdout is kernel_stdout
    print("after")
    assert log.read_text() == "qpOASES notice\nC line\npython line\n"
    assert kernel_stdout.getvalue() == "after\n"
