"""Fixed interventions of a synergy-driven design (:func:`nmsm.ocp.design`): a prescribed
exoskeleton torque, an orthosis' passive spring and added electrical stimulation, as
profiles over the gait cycle. Numerics only: arrays in, arrays out.

The cycle phase ``phase`` lies in [0, 1), 0 = the start of the reference cycle. Moments
act on a model coordinate in its own positive direction. Units: N m, rad, excitation 0-1.
"""
from __future__ import annotations

import numpy as np

from ..errors import SettingsError


def periodic_profile(knots, phase):
    """Values at ``phase`` of a periodic piecewise-linear profile through ``knots``
    (values at the phases j / n, j = 0 .. n - 1; the last knot joins the first)."""
    knots = np.asarray(knots, dtype=float).ravel()
    if knots.size < 2 or not np.all(np.isfinite(knots)):
        raise SettingsError(f"a periodic profile needs at least 2 finite knot values, got "
                            f"{knots.tolist()}")
    n = knots.size
    phase = np.mod(np.asarray(phase, dtype=float), 1.0)
    return np.interp(phase, np.arange(n + 1) / n, np.r_[knots, knots[0]])


def orthosis_moment(stiffness, neutral_angle, angle):
    """Passive moment (N m) of a rotational spring of ``stiffness`` (N m/rad) about
    ``neutral_angle`` (rad) at the coordinate's ``angle`` (rad): ``-k (q - q0)``."""
    return -float(stiffness) * (np.asarray(angle, dtype=float) - float(neutral_angle))


def stimulation_excitation(stimulation: dict, phase, muscle_names):
    """Added excitation (nodes, muscles) of ``stimulation`` {muscle: (amplitude, windows)}
    at ``phase``: each muscle's amplitude inside its windows ``[start, end)`` (fractions of
    the cycle, start < end, within [0, 1]), 0 outside; columns in ``muscle_names`` order.
    SettingsError for an unknown muscle, a bad window or an amplitude outside [0, 1]."""
    phase = np.mod(np.asarray(phase, dtype=float).ravel(), 1.0)
    names = list(muscle_names)
    out = np.zeros((phase.size, len(names)))
    for muscle, entry in dict(stimulation).items():
        if muscle not in names:
            raise SettingsError(f"stimulation: '{muscle}' is not a muscle (muscles: "
                                f"{', '.join(names)})")
        try:
            amplitude, windows = entry
            amplitude = float(amplitude)
            windows = [(float(a), float(b)) for a, b in windows]
        except (TypeError, ValueError):
            raise SettingsError(f"stimulation['{muscle}'] must be (amplitude, [(start, end), "
                                f"...]), got {entry!r}") from None
        if not 0.0 <= amplitude <= 1.0:
            raise SettingsError(f"stimulation['{muscle}']: the amplitude must lie within "
                                f"[0, 1], got {amplitude}")
        on = np.zeros(phase.size, bool)
        for start, end in windows:
            if not 0.0 <= start < end <= 1.0:
                raise SettingsError(f"stimulation['{muscle}']: a window must be (start, end) "
                                    f"with 0 <= start < end <= 1, got ({start}, {end})")
            on |= (phase >= start) & (phase < end)
        out[on, names.index(muscle)] += amplitude
    return out


def intervention_profiles(muscles, phase, exoskeleton_torque=None, orthosis=None,
                          stimulation=None):
    """The checked interventions of a design at the node ``phase``: (prescribed torques
    {coordinate: (nodes,) N m}, orthoses {coordinate: (stiffness, neutral angle)}, added
    excitation (nodes, muscles) or None, settings to record)."""
    coordinates = list(muscles.coordinates)

    def check_coordinate(what, name):
        if name not in coordinates:
            raise SettingsError(f"{what}: '{name}' is not a muscle-actuated coordinate "
                                f"({', '.join(coordinates)})")

    torques = {}
    for name, knots in dict(exoskeleton_torque or {}).items():
        check_coordinate("exoskeleton_torque", name)
        torques[str(name)] = periodic_profile(knots, phase)
    springs = {}
    for name, entry in dict(orthosis or {}).items():
        check_coordinate("orthosis", name)
        try:
            stiffness, neutral = (float(x) for x in entry)
        except (TypeError, ValueError):
            raise SettingsError(f"orthosis['{name}'] must be (stiffness N m/rad, neutral "
                                f"angle rad), got {entry!r}") from None
        if not (np.isfinite(stiffness) and stiffness >= 0 and np.isfinite(neutral)):
            raise SettingsError(f"orthosis['{name}']: the stiffness must be finite and >= 0 "
                                f"and the neutral angle finite, got ({stiffness}, {neutral})")
        springs[str(name)] = (stiffness, neutral)
    excitation = None
    if stimulation:
        excitation = stimulation_excitation(stimulation, phase, muscles.muscle_names)
    settings = dict(
        exoskeleton_torque={k: np.asarray(v, float).ravel().tolist()
                            for k, v in dict(exoskeleton_torque or {}).items()},
        orthosis={k: list(v) for k, v in springs.items()},
        stimulation={m: [float(a), [list(map(float, w)) for w in ws]]
                     for m, (a, ws) in dict(stimulation or {}).items()})
    return torques, springs, excitation, settings

