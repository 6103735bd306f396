"""This process's C-level console output into a file (IPOPT's and OpenSim Moco's reports),
and IPOPT's iteration lines read back from such a file.

Imports neither casadi nor opensim, so both the nmsm process and the OpenSim worker use it.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import re
import sys


def _flush_c_stdio():
    """Flush the C library's stdio buffers (``fflush(NULL)``). When fd 1 is not a terminal
    (a Jupyter kernel's, a pipe), C's stdout is block-buffered: without this flush, text a
    solver printed inside the redirect would leave the buffer only after fd 1 is restored."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):   # no C library handle (e.g. Windows)
        pass


@contextlib.contextmanager
def console_to(path, working_folder=None):
    """Send file descriptor 1 (C-level stdout, which IPOPT and OpenSim write to) and
    Python's ``sys.stdout`` (which CasADi's solver plugins such as qpOASES print through; in
    a Jupyter kernel it is not fd 1) to ``path`` (overwritten, line-buffered so the two
    streams interleave by whole lines) for the ``with`` block; optionally work in
    ``working_folder`` meanwhile (Moco writes its stop file into the working folder). All
    are restored on leaving, also on an exception."""
    sys.stdout.flush()
    _flush_c_stdio()
    saved, cwd = os.dup(1), os.getcwd()
    try:
        with open(path, "w", buffering=1) as f:
            os.dup2(f.fileno(), 1)
            if working_folder is not None:
                os.chdir(working_folder)
            try:
                with contextlib.redirect_stdout(f):
                    yield
            finally:
                f.flush()
                _flush_c_stdio()
                os.dup2(saved, 1)
                os.chdir(cwd)
    finally:
        os.close(saved)


_ITERATION = re.compile(r"^\s*(\d+)(r?)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+\S+\s+\S+\s+\S+\s+(\S+)")


def ipopt_iterations(log_path):
    """IPOPT's iteration lines in a console log (print level 5): a list of dicts with
    ``iteration``, ``restoration`` (bool), ``objective``, ``inf_pr`` (max constraint
    violation), ``inf_du`` (scaled dual infeasibility), ``lg_mu`` and ``alpha_pr``; empty
    when the log has none (print level below 5)."""
    out = []
    with open(log_path, errors="replace") as f:
        for line in f:
            m = _ITERATION.match(line)
            if not m:
                continue
            try:
                values = [float(v) for v in m.group(3, 4, 5)]
                lg_mu = float(m.group(6))
                alpha = float(m.group(7).rstrip("hHfFkKnNwWsStTrR"))
            except ValueError:
                continue
            out.append(dict(iteration=int(m.group(1)), restoration=bool(m.group(2)),
                            objective=values[0], inf_pr=values[1], inf_du=values[2],
                            lg_mu=lg_mu, alpha_pr=alpha))
    return out
