"""Worker-side OpenSim tasks of muscle-tendon personalization (:mod:`nmsm.mtp`).

Imports opensim, never casadi (see :mod:`nmsm._opensim`): :func:`write_muscle_parameters`
(a model copy with personalized muscle parameters) and :func:`muscle_parameters` (read
them back).
"""
from __future__ import annotations

import os

import opensim

from ..errors import ModelError, OpenSimError
from .core import read_model, write_model

opensim.Logger.removeFileSink()

_KEYS = ("optimal_fiber_length", "tendon_slack_length", "max_isometric_force")


def write_muscle_parameters(model_path, out_path, values):
    """Copy ``model_path`` to ``out_path`` with new muscle parameters.

    ``values``: muscle name -> {"optimal_fiber_length": m, "tendon_slack_length": m,
    "max_isometric_force": N} (any subset of the keys). The model is written to a
    temporary file next to ``out_path``, reloaded by OpenSim to check that it loads and
    holds the new values, then renamed into place. Returns the values read back.
    """
    model_path = os.path.abspath(str(model_path))
    out_path = os.path.abspath(str(out_path))
    model, _ = read_model(model_path, initialize=False)
    muscles = model.getMuscles()
    for name, entry in values.items():
        index = muscles.getIndex(name)
        if index < 0:
            raise ModelError(f"{model_path}: no muscle named '{name}'")
        muscle = muscles.get(index)
        for key, value in entry.items():
            if key not in _KEYS:
                raise ModelError(f"muscle '{name}': unknown parameter '{key}'")
            if not value > 0:
                raise ModelError(f"muscle '{name}': {key} must be positive, got {value}")
        if "optimal_fiber_length" in entry:
            muscle.setOptimalFiberLength(float(entry["optimal_fiber_length"]))
        if "tendon_slack_length" in entry:
            muscle.setTendonSlackLength(float(entry["tendon_slack_length"]))
        if "max_isometric_force" in entry:
            muscle.setMaxIsometricForce(float(entry["max_isometric_force"]))
    with write_model(model, out_path) as check:
        read = muscle_parameters(check, list(values))
        for name, entry in values.items():
            for key, value in entry.items():
                if abs(read[name][key] - float(value)) > 1e-9 * max(1.0, abs(float(value))):
                    raise OpenSimError(f"{out_path}: muscle '{name}' {key} reads back as "
                                       f"{read[name][key]}, expected {value}")
    return read


def muscle_parameters(model_or_path, names=None):
    """muscle name -> {optimal_fiber_length, tendon_slack_length, max_isometric_force} as
    OpenSim reads them (``model_or_path``: an opensim.Model or a path)."""
    model = model_or_path
    if not isinstance(model, opensim.Model):
        model, _ = read_model(model_or_path, quiet=True, initialize=False)
    muscles = model.getMuscles()
    if names is None:
        names = [muscles.get(i).getName() for i in range(muscles.getSize())]
    out = {}
    for name in names:
        index = muscles.getIndex(name)
        if index < 0:
            raise ModelError(f"no muscle named '{name}' in the model")
        m = muscles.get(index)
        out[name] = {"optimal_fiber_length": m.getOptimalFiberLength(),
                     "tendon_slack_length": m.getTendonSlackLength(),
                     "max_isometric_force": m.getMaxIsometricForce()}
    return out
