"""Synergy-driven muscles (:class:`MuscleActuation`: fixed synergy vectors, polynomial
surrogate geometry, rigid-tendon Hill muscles) and the synergy and muscle activation
targets at the mesh nodes. Units: SI, radians.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from ..errors import DataError, ModelError, SettingsError
from ..results import read_json
from ..runtime import write_json
from .data import GaitData, resample
from .torque_model import TorqueDrivenModel, coordinate_bounds


@dataclass
class MuscleActuation:
    """Synergy-driven muscles on some actuated coordinates (the synergy-driven problem).

    ``coordinates``: the muscle-actuated free coordinates, whose inverse-dynamics moments
    must equal the muscle moments; ``surrogate``: muscle-tendon geometry
    (:class:`nmsm.surrogate.MuscleSurrogate`, its coordinates free coordinates of the
    model); ``parameters``: rigid-tendon Hill parameters (:class:`nmsm.muscle.MuscleParameters`)
    of ``surrogate.muscle_names``; ``synergy_weights``: fixed synergy vectors
    (n_synergies, n_muscles), non-negative. Activations ``a = W^T c`` from the synergy
    activations ``c`` (the controls), tendon forces by :func:`nmsm.muscle.muscle_tendon_force`,
    moments ``M_j = sum_m r_mj F_m`` (N m).
    """
    coordinates: list
    surrogate: object
    parameters: object
    synergy_weights: np.ndarray
    pennation: str = "constant_angle"
    strength: dict = field(default_factory=dict)

    def __post_init__(self):
        self.coordinates = [str(c) for c in self.coordinates]
        self.strength = {str(k): float(v) for k, v in dict(self.strength).items()}
        unknown = [m for m in self.strength if m not in self.surrogate.muscle_names]
        if unknown:
            raise ModelError(f"strength scales for unknown muscle(s) {unknown} (muscles: "
                             f"{', '.join(self.surrogate.muscle_names)})")
        bad = {m: v for m, v in self.strength.items() if not (np.isfinite(v) and v >= 0)}
        if bad:
            raise SettingsError(f"strength scales must be finite and >= 0 (0 = removed): {bad}")
        self.synergy_weights = np.atleast_2d(np.asarray(self.synergy_weights, dtype=float))
        muscles = list(self.surrogate.muscle_names)
        if list(self.parameters.names) != muscles:
            raise ModelError(f"muscle parameters are for {list(self.parameters.names)}, the "
                             f"surrogate for {muscles}")
        if self.synergy_weights.shape[1] != len(muscles):
            raise DataError(f"synergy weights have {self.synergy_weights.shape[1]} columns for "
                            f"{len(muscles)} muscles ({', '.join(muscles)})")
        if not np.all(np.isfinite(self.synergy_weights)) or self.synergy_weights.min() < 0:
            raise DataError("synergy weights must be finite and non-negative")
        missing = [c for c in self.coordinates if c not in self.surrogate.coordinate_names]
        if missing:
            raise ModelError(f"muscle-actuated coordinates {missing} are not coordinates of "
                             f"the surrogate ({', '.join(self.surrogate.coordinate_names)})")

    @property
    def muscle_names(self) -> list:
        return list(self.surrogate.muscle_names)

    @property
    def n_synergies(self) -> int:
        return int(self.synergy_weights.shape[0])

    def save(self, path) -> Path:
        """Write everything (surrogate, parameters, synergy vectors, strength) as JSON."""
        p = self.parameters
        return write_json(path, dict(
            coordinates=self.coordinates, surrogate=self.surrogate.to_dict(),
            parameters={"names": list(p.names), **{k: np.asarray(getattr(p, k)).tolist()
                                                   for k in p._ARRAYS}},
            synergy_weights=self.synergy_weights.tolist(), pennation=self.pennation,
            strength=self.strength))

    @classmethod
    def load(cls, path) -> "MuscleActuation":
        from ..muscle import MuscleParameters
        from ..surrogate import MuscleSurrogate

        path = Path(path)
        d = read_json(path, "muscles file", "muscles file")
        try:
            return cls(d["coordinates"], MuscleSurrogate.from_dict(d["surrogate"], str(path)),
                       MuscleParameters(**{k: (v if k == "names" else np.asarray(v, float))
                                           for k, v in d["parameters"].items()}),
                       np.asarray(d["synergy_weights"], dtype=float), d["pennation"],
                       d.get("strength", {}))
        except (KeyError, TypeError) as exc:
            raise DataError(f"not a muscles file (missing or bad {exc})", path=path) from None

    def with_strength(self, scales: dict) -> "MuscleActuation":
        """A copy whose muscles' maximum isometric forces are scaled by ``scales``
        ({muscle: factor >= 0}; 0 removes the muscle, passive force included), on top of
        the scales already set."""
        merged = dict(self.strength)
        for name, factor in dict(scales).items():
            merged[str(name)] = merged.get(str(name), 1.0) * float(factor)
        return MuscleActuation(list(self.coordinates), self.surrogate, self.parameters,
                               self.synergy_weights, self.pennation, merged)

    def strength_vector(self) -> np.ndarray:
        """Per-muscle strength scale (n_muscles,), 1 where none is set."""
        return np.array([self.strength.get(m, 1.0) for m in self.muscle_names])

    def check(self, model: "TorqueDrivenModel"):
        not_free = [c for c in self.surrogate.coordinate_names if c not in model.free]
        if not_free:
            raise ModelError(f"surrogate coordinates {not_free} are not free coordinates of "
                             f"{model.skeleton.path}")
        not_actuated = [c for c in self.coordinates if c not in model.actuated]
        if not_actuated:
            raise ModelError(f"muscle-actuated coordinates {not_actuated} are not actuated "
                             f"coordinates of {model.skeleton.path}")

    def casadi_function(self, model: "TorqueDrivenModel", variable_strength=(),
                        added_excitation=False) -> ca.Function:
        """Function (q, u, c) -> (muscle moments on :attr:`coordinates` (N m), activations)
        of one node; q, u the model's free coordinates and speeds. Tendon forces are scaled
        by :attr:`strength`; with ``variable_strength`` (muscle names) the function takes a
        further input, the strength scales of those muscles (replacing their fixed ones);
        with ``added_excitation`` a last input ``e`` (n_muscles), an excitation added to
        the synergies' (e.g. electrical stimulation): ``a = W^T c + e``."""
        from ..muscle import muscle_tendon_force

        self.check(model)
        nf = len(model.free)
        q, u, c = ca.SX.sym("q", nf), ca.SX.sym("u", nf), ca.SX.sym("c", self.n_synergies)
        cols = [model.index[n] for n in self.surrogate.coordinate_names]
        length, arms, velocity = self.surrogate.casadi_functions()["geometry"](q[cols], u[cols])
        activation = ca.DM(self.synergy_weights.T) @ c
        e = ca.SX.sym("e", len(self.muscle_names))
        if added_excitation:
            activation = activation + e
        force = muscle_tendon_force(activation.T, length.T, velocity.T, self.parameters,
                                    self.pennation)
        scale = ca.SX(ca.DM(self.strength_vector()))
        inputs, names = [q, u, c], ["q", "u", "c"]
        if len(variable_strength):
            unknown = [m for m in variable_strength if m not in self.muscle_names]
            if unknown:
                raise SettingsError(f"strength variables for unknown muscle(s) {unknown} "
                                    f"(muscles: {', '.join(self.muscle_names)})")
            s = ca.SX.sym("strength", len(variable_strength))
            for k, m in enumerate(variable_strength):
                scale[self.muscle_names.index(m)] = s[k]
            inputs.append(s)
            names.append("strength")
        if added_excitation:
            inputs.append(e)
            names.append("e")
        moments = arms.T @ (force.T * scale)
        rows = [self.surrogate.coordinate_names.index(n) for n in self.coordinates]
        return ca.Function("muscle_moments", inputs, [moments[rows], activation],
                           names, ["moments", "activations"])

    def evaluate(self, model, q, u, c, added_excitation=None):
        """Muscle moments (n, n_coordinates) and activations (n, n_muscles) at nodes;
        ``added_excitation`` (n, n_muscles) adds to the synergies' excitation."""
        extra = () if added_excitation is None else (np.atleast_2d(added_excitation).T,)
        f = self.casadi_function(model, added_excitation=bool(extra)).map(
            np.atleast_2d(q).shape[0])
        moments, activation = f(np.atleast_2d(q).T, np.atleast_2d(u).T, np.atleast_2d(c).T,
                                *extra)
        return np.asarray(moments).T, np.asarray(activation).T


def synergy_nodes(values, data: GaitData, phase, n_synergies):
    """Synergy activations (DataFrame indexed by time, or array on ``data.time``) at the
    node phases, linearly interpolated, (N+1, n_synergies)."""
    if isinstance(values, pd.DataFrame):
        t = values.index.to_numpy(dtype=float)
        v = values.to_numpy(dtype=float)
    else:
        v = np.atleast_2d(np.asarray(values, dtype=float))
        t = data.time
        if v.shape[0] != len(t):
            raise DataError(f"synergy activations have {v.shape[0]} rows for {len(t)} frames")
    if v.shape[1] != n_synergies:
        raise DataError(f"synergy activations have {v.shape[1]} columns for {n_synergies} "
                        "synergies")
    if not np.all(np.isfinite(v)):
        raise DataError("synergy activations are not finite")
    if t[0] > data.time[0] + 1e-9 or t[-1] < data.time[-1] - 1e-9:
        raise DataError(f"synergy activations cover {t[0]}-{t[-1]} s, the cycle "
                        f"{data.time[0]}-{data.time[-1]} s")
    tn = data.time[0] + np.asarray(phase) * data.duration
    return np.clip(resample(t, v, tn, "linear"), 0.0, None)


def activation_nodes(values, data: GaitData, phase, muscles: MuscleActuation):
    """Muscle activation targets at the node phases: (indices of the tracked muscles,
    (N+1, n_tracked) values). ``values``: a DataFrame indexed by time whose columns are
    muscle names (any subset), or an array (frames of ``data.time``, every muscle in
    ``muscles.muscle_names`` order)."""
    names = muscles.muscle_names
    if isinstance(values, pd.DataFrame):
        unknown = [str(m) for m in values.columns if str(m) not in names]
        if unknown:
            raise ModelError(f"activation_target: unknown muscle(s) {unknown} (muscles: "
                             f"{', '.join(names)})")
        tracked = [names.index(str(m)) for m in values.columns]
        t = values.index.to_numpy(dtype=float)
        v = values.to_numpy(dtype=float)
    else:
        v = np.atleast_2d(np.asarray(values, dtype=float))
        t = data.time
        if v.shape != (len(t), len(names)):
            raise DataError(f"activation_target: an array must be (frames {len(t)}, muscles "
                            f"{len(names)}: {', '.join(names)}), got {v.shape}; use a "
                            "DataFrame with muscle columns for a subset")
        tracked = list(range(len(names)))
    if not tracked:
        raise DataError("activation_target has no muscle columns")
    if len(set(tracked)) != len(tracked):
        raise DataError("activation_target names a muscle twice")
    if not np.all(np.isfinite(v)):
        bad = np.argwhere(~np.isfinite(v))[0]
        raise DataError(f"activation_target is not finite (row {bad[0]}, muscle "
                        f"'{names[tracked[bad[1]]]}')")
    if v.min() < 0 or v.max() > 1:
        raise DataError("activation_target must lie within [0, 1]")
    if t[0] > data.time[0] + 1e-9 or t[-1] < data.time[-1] - 1e-9:
        raise DataError(f"activation_target covers {t[0]}-{t[-1]} s, the cycle "
                        f"{data.time[0]}-{data.time[-1]} s")
    tn = data.time[0] + np.asarray(phase) * data.duration
    return tracked, resample(t, v, tn, "linear")


def muscle_coordinate_bounds(model, muscles, coordinates, margin=0.05):
    """:func:`coordinate_bounds`, the surrogate's coordinates further held within the
    box its polynomials were fitted on (``fit_info["_sampling"]``), widened to include
    ``coordinates``: outside it the polynomial lengths and moment arms extrapolate."""
    lo, hi = coordinate_bounds(model, coordinates, margin)
    sampling = getattr(muscles.surrogate, "fit_info", {}).get("_sampling")
    if sampling:
        for k, name in enumerate(muscles.surrogate.coordinate_names):
            i = model.index[name]
            lo[i] = max(lo[i], min(sampling["low"][k], coordinates[:, i].min()))
            hi[i] = min(hi[i], max(sampling["high"][k], coordinates[:, i].max()))
    return lo, hi


