"""This process's C-level console output into a file (IPOPT's and OpenSim Moco's reports),
and IPOPT's iteration lines read back from such a file.

Imports neither casadi nor opensim, so both the nmsm process and the OpenSim worker use it.
"""
from __future__ import annotations

import contextlib
import os
import re
import sys


@contextlib.contextmanager
def console_to(path, working_folder=None):
    """Send file descriptor 1 (C-level stdout, which IPOPT and OpenSim write to, and
    Python's ``sys.stdout``) to ``path`` (overwritten) for the ``with`` block; optionally
    work in ``working_folder`` meanwhile (Moco writes its stop file into the working
    folder). Both are restored on leaving, also on an exception."""
    sys.stdout.flush()
    saved, cwd = os.dup(1), os.getcwd()
    try:
        with open(path, "w") as f:
            os.dup2(f.fileno(), 1)
            if working_folder is not None:
                os.chdir(working_folder)
            try:
                yield
            finally:
                sys.stdout.flush()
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
