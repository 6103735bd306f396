"""Kill-and-resume of a command-line run (used by tests/test_resume*.py).

:func:`kill_after_checkpoint` starts ``python -m nmsm.cli PHASE settings.toml`` in its own
process group, waits for the phase's first checkpoint file, waits a random short delay and
SIGKILLs the whole group (the OpenSim worker too, like a laptop that dies);
:func:`rerun` runs the same command to its end; :func:`assert_same_results` compares every
storage file of two results folders; :func:`assert_clean` checks that nothing temporary is
left.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from nmsm import io, results
from nmsm.errors import DataError


def command(phase, settings_path):
    return [sys.executable, "-m", "nmsm.cli", phase, str(settings_path)]


def environment(**extra):
    env = dict(os.environ, NMSM_NO_PROGRESS="1")
    env.update({k: str(v) for k, v in extra.items()})
    return env


def kill_after_checkpoint(phase, settings_path, folder, pattern, rng, max_delay, env,
                          timeout=300.0, attempts=3, argv=None) -> float:
    """Start the run, SIGKILL it ``uniform(0, max_delay)`` s after ``folder/pattern``
    appears; return the delay. Repeated (up to ``attempts``) in the rare case that the
    checkpoint had been cleared by the time of the kill. ``argv``: another command than
    ``nmsm PHASE settings_path`` (run in the settings file's folder)."""
    folder = Path(folder)
    log = Path(settings_path).with_suffix(".killed.txt")
    for _ in range(attempts):
        with open(log, "w") as out:
            proc = subprocess.Popen(argv or command(phase, settings_path),
                                    cwd=Path(settings_path).parent,
                                    env=env, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        start = time.monotonic()
        try:
            while not list(folder.glob(pattern)):
                if proc.poll() is not None:
                    raise AssertionError(f"{phase} ended (status {proc.returncode}) before "
                                         f"its first checkpoint:\n{log.read_text()[-3000:]}")
                if time.monotonic() - start > timeout:
                    raise AssertionError(f"{phase}: no checkpoint after {timeout} s")
                time.sleep(0.005)
            delay = float(rng.uniform(0.0, max_delay))
            time.sleep(delay)
            assert proc.poll() is None, (f"{phase} finished {delay:.2f} s after its first "
                                         "checkpoint, before the kill: choose a longer case")
            os.killpg(proc.pid, signal.SIGKILL)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        # never a half result: either no result.json or a complete one
        try:
            results.read_metadata(folder, phase_name(phase))
        except DataError as exc:
            assert "missing" in str(exc), exc
        if list(folder.glob(pattern)):
            return delay
    raise AssertionError(f"{phase}: every kill came after the checkpoint was cleared")


def phase_name(phase):
    """The phase recorded in result.json for a command-line phase."""
    return {"track": "ocp", "tracking": "ocp", "verify": "ocp", "design": "ocp"}.get(phase,
                                                                                      phase)


def rerun(phase, settings_path, env, timeout=600.0, argv=None) -> str:
    """Run the command to its end; return its console output (the log lines)."""
    proc = subprocess.run(argv or command(phase, settings_path), cwd=Path(settings_path).parent,
                          env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def assert_same_results(a, b, rtol, atol, relative_to_column=False):
    """Every .sto/.mot file of results folder ``a`` equals the one in ``b`` (with
    ``relative_to_column``, ``atol`` is a fraction of each column's largest magnitude: for
    a calibration whose solver tolerance bounds the cost, not every parameter)."""
    a, b = Path(a), Path(b)
    tables = sorted(p.relative_to(a) for p in a.rglob("*") if p.suffix in (".sto", ".mot"))
    assert tables, f"no storage files in {a}"
    for name in tables:
        x, y = io.read_storage(a / name), io.read_storage(b / name)
        assert list(x.columns) == list(y.columns), name
        # time too: a free final time (design, verification) is a solution variable
        np.testing.assert_allclose(y.index, x.index, rtol=0, atol=max(atol, 1e-9),
                                   err_msg=str(name))
        want, got = x.to_numpy(), y.to_numpy()
        # relative to a column, plus 1e-6 of the table's largest value and 1e-6 absolute
        # (the solvers' constraint tolerance) for columns near zero (residual moments)
        scale = np.abs(want).max(axis=0)
        tol = (atol * scale + 1e-6 * (1.0 + scale.max()) if relative_to_column else atol) \
            + rtol * np.abs(want)
        worst = np.unravel_index(np.argmax(np.abs(got - want) - tol), want.shape)
        assert np.all(np.abs(got - want) <= tol), (
            f"{name}: column {x.columns[worst[1]]}, row {worst[0]}: {got[worst]!r} != "
            f"{want[worst]!r} (tolerance {np.broadcast_to(tol, want.shape)[worst]:.3g})")
    return len(tables)


def assert_clean(folder, pattern):
    """No checkpoint, lock, lock guard or temporary file left in ``folder``."""
    folder = Path(folder)
    left = [p.relative_to(folder) for p in folder.rglob("*")
            if p.match(pattern) or p.name.endswith(".tmp") or p.name.startswith(".nmsm.lock")]
    assert not left, f"left in {folder}: {left}"


def slow_toy_predictor(folder, intervention):
    """The challenge's toy predictor (tests/challenge_toy.py) taking ``TOY_SECONDS`` (s)
    per entry, so that a scoring run can be killed between two entries."""
    from challenge_toy import toy_predictor

    time.sleep(float(os.environ.get("TOY_SECONDS", "0")))
    return toy_predictor(folder, intervention)

