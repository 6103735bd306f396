"""A submission's intervention as time profiles on a gait cycle, the inputs a prediction
needs. Numerics only: arrays in, arrays out.

The cycle phase ``phi`` in [0, 1) starts at the paretic heel strike. Sign conventions: the
exoskeleton's torque is given plantarflexion positive; the model's ankle coordinate
(``ankle_angle_r``) is dorsiflexion positive, so the moment on that coordinate is its
negative. Units: N m, rad, rad/s, kg, s. The profiles' numerics are the design
problem's (:mod:`nmsm.ocp.interventions`), so the scorer and the prediction agree.
"""
from __future__ import annotations

import numpy as np

from ..errors import DataError
from ..ocp.interventions import orthosis_moment, periodic_profile, stimulation_excitation
from .measures import positive_power
from .submission import AFO, Exoskeleton


def cycle_phase(time, heel_strike, cycle_time):
    """Phase in [0, 1) of ``time`` (s) in a periodic cycle of ``cycle_time`` (s) that
    starts at the paretic ``heel_strike`` (s)."""
    if not cycle_time > 0:
        raise DataError(f"cycle_phase: cycle_time must be > 0 s, got {cycle_time}")
    return np.mod((np.asarray(time, float) - heel_strike) / cycle_time, 1.0)


def exoskeleton_torque(exo: Exoskeleton, phase, body_mass):
    """Plantarflexion torque (N m) at ``phase``: the nodes (N m/kg) at phases k / n,
    linear in between, periodic (the last node joins the first), times ``body_mass``."""
    return body_mass * periodic_profile(exo.torque_per_kg, phase)


def exoskeleton_ankle_moment(exo: Exoskeleton, phase, body_mass):
    """The exoskeleton's moment on the model's ankle coordinate (dorsiflexion positive)."""
    return -exoskeleton_torque(exo, phase, body_mass)


def exoskeleton_positive_power(exo: Exoskeleton, time, ankle_speed, heel_strike,
                               body_mass):
    """Mean positive power (W/kg) of the exoskeleton over one predicted cycle ``time``
    (s, last = first + cycle time) at the model's ankle speed (rad/s, dorsiflexion
    positive); the budget of :data:`nmsm.challenge.rules.LIMITS` applies to it."""
    time = np.asarray(time, float)
    phase = cycle_phase(time, heel_strike, time[-1] - time[0])
    moment = exoskeleton_ankle_moment(exo, phase, body_mass)
    return positive_power(time, moment, ankle_speed) / body_mass


def afo_moment(afo: AFO, ankle_angle, body_mass):
    """The orthosis' passive moment (N m) on the ankle coordinate at ``ankle_angle`` (rad,
    dorsiflexion positive): ``-k m (q - q0)``, k per kg, q0 the neutral angle."""
    return orthosis_moment(afo.stiffness_per_kg * body_mass, np.deg2rad(afo.neutral_angle),
                           ankle_angle)


def fes_excitation(channels, phase, muscle_names):
    """Added excitation (frames, muscles) of the FES ``channels`` at ``phase``: each
    channel's amplitude inside its windows ``[start, end)`` (% of the cycle), 0 outside;
    columns in the order of ``muscle_names`` (DataError for a channel's muscle not in it)."""
    names = list(muscle_names)
    for ch in channels:
        if ch.muscle not in names:
            raise DataError(f"FES muscle '{ch.muscle}' is not a muscle of the prediction "
                            f"({len(names)} muscles)")
    return stimulation_excitation(stimulation(channels), phase, names)


def stimulation(channels) -> dict:
    """The ``stimulation`` argument of :func:`nmsm.ocp.design` for FES ``channels``:
    {muscle: (amplitude, windows as fractions of the cycle)} (one channel per muscle)."""
    return {ch.muscle: (float(ch.amplitude), [(a / 100.0, b / 100.0) for a, b in ch.windows])
            for ch in channels}


def strength_scales(strength_training: dict) -> dict:
    """{muscle: scale of the maximum isometric force} (1 + increase), the ``strength``
    argument of :func:`nmsm.ocp.design`."""
    return {m: 1.0 + float(v) for m, v in strength_training.items()}
