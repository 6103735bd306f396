"""The data of muscle-tendon personalization (MTP): design variables, options, trials, result.

- :data:`VARIABLES`, :data:`DEFAULT_BOUNDS`, :data:`DEFAULT_INITIAL`: the six design variables
  per muscle (electromechanical delay s, activation time constant s, activation shape
  factor, EMG scale, optimal fibre length scale, tendon slack length scale) with the
  reference pipeline's bounds and initial values;
- :class:`CostTerm`, :func:`default_cost_terms`, :class:`MTPOptions`: what to calibrate and how;
- :class:`MTPTrial` (EMG-driven trial) and :class:`PassiveTrial`;
- :class:`MTPResult`: the calibrated parameters and model outputs, with ``save``/``load``
  (OpenSim ``.sto`` files, the personalized ``.osim`` and ``result.json``).

The model and the calibration are in :mod:`nmsm.mtp_calibration`, the phase (file
readers, settings, command line) in :mod:`nmsm.mtp`. Units: SI (s, m, N, N m, rad).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import results
from .errors import DataError, SettingsError
from .muscle import MuscleParameters

#: the design variables, per muscle (or per group of muscles sharing them)
VARIABLES = (
    "electromechanical_delay",      # s
    "activation_time_constant",     # s
    "activation_shape_factor",      # dimensionless, 0 = linear
    "emg_scale",                    # dimensionless
    "optimal_fiber_length_scale",   # multiplies the model's optimal fibre length
    "tendon_slack_length_scale",    # multiplies the model's tendon slack length
)
#: EMG-to-activation variables (those a synergy-extrapolated muscle keeps, except the scale)
ACTIVATION_VARIABLES = VARIABLES[:4]

#: bounds of the reference pipeline (its delays are in 0.1 s and time constants in 0.01 s)
DEFAULT_BOUNDS = {
    "electromechanical_delay": (0.0, 0.125),
    "activation_time_constant": (0.0075, 0.035),
    "activation_shape_factor": (0.0, 0.35),
    "emg_scale": (0.05, 1.0),
    "optimal_fiber_length_scale": (0.6, 1.4),
    "tendon_slack_length_scale": (0.6, 1.4),
}
#: initial values of the reference pipeline
DEFAULT_INITIAL = {
    "electromechanical_delay": 0.05,
    "activation_time_constant": 0.015,
    "activation_shape_factor": 0.05,
    "emg_scale": 0.5,
    "optimal_fiber_length_scale": 1.0,
    "tendon_slack_length_scale": 1.0,
}


@dataclass
class CostTerm:
    """One cost term: residual (value - error_center) / allowable_error.

    ``error_center`` None means "the initial value" (deviation terms) or 0 (errors).
    """

    enabled: bool = True
    allowable_error: float = 1.0
    error_center: float | None = None


def default_cost_terms() -> dict:
    """The cost terms and allowable errors of the reference's MTP settings (SI units)."""
    return {
        # tracking
        "inverse_dynamics_joint_moment": CostTerm(True, 2.5),          # N m
        "passive_joint_moment": CostTerm(True, 2.0),                   # N m, passive trials
        # deviations of the design variables from their centres
        "electromechanical_delay": CostTerm(False, 0.05),              # s
        "activation_time_constant": CostTerm(True, 0.02, 0.015),       # s
        "activation_shape_factor": CostTerm(True, 0.1, 0.0),
        "emg_scale": CostTerm(True, 0.2, 0.3),
        "optimal_fiber_length_scale": CostTerm(True, 0.1, 1.0),
        "tendon_slack_length_scale": CostTerm(True, 0.1, 1.0),
        # normalized fibre length curves stay near their initial (length-initialized) curves
        "normalized_fiber_length": CostTerm(True, 0.05),
        # fibre lengths stay inside [min, max] (Appendix A: 0.3 < l~ < 1.3)
        "normalized_fiber_length_limits": CostTerm(True, 0.01),
        "passive_muscle_force": CostTerm(True, 50.0),                  # N
        # similarity inside muscle groups
        "grouped_normalized_fiber_length": CostTerm(True, 0.05),
        "grouped_emg_scale": CostTerm(True, 0.1),
        "grouped_electromechanical_delay": CostTerm(True, 0.02),       # s
        # synergy extrapolation
        "extrapolated_muscle_activation": CostTerm(True, 0.5),
        "muscle_excitation_limit": CostTerm(True, 0.05),               # excitation above 1
        # synergy-built (extrapolated or residual) excitations must not go below 0
        "negative_muscle_excitation": CostTerm(True, 0.0005),
        "residual_muscle_excitation": CostTerm(True, 0.05),            # synergy residuals
    }


@dataclass
class MTPOptions:
    """What to calibrate and how (every field has the reference pipeline's default).

    ``optimize``: variable -> bool (switch each design variable on or off);
    ``bounds``/``initial``: variable -> (lower, upper) / initial value, or a dict
    muscle -> value for per-muscle initial values; ``shared_groups``: group name ->
    muscles that share one value of every variable in ``shared_variables``;
    ``activation_groups`` / ``fiber_length_groups``: groups for the similarity terms;
    ``synergy_muscles``: muscles without EMG, extrapolated from ``n_synergies`` synergies.
    """

    optimize: dict = field(default_factory=lambda: {v: True for v in VARIABLES})
    bounds: dict = field(default_factory=lambda: dict(DEFAULT_BOUNDS))
    initial: dict = field(default_factory=lambda: dict(DEFAULT_INITIAL))
    shared_groups: dict = field(default_factory=dict)
    shared_variables: tuple = ACTIVATION_VARIABLES
    activation_groups: dict = field(default_factory=dict)
    fiber_length_groups: dict = field(default_factory=dict)
    synergy_muscles: list = field(default_factory=list)
    n_synergies: int = 3
    synergy_weight_bounds: tuple = (0.0, 1.0)
    residual_excitations: bool = False
    residual_weight_bounds: tuple = (-0.5, 0.5)
    cost_terms: dict = field(default_factory=default_cost_terms)
    normalized_fiber_length_range: tuple = (0.3, 1.3)
    max_iterations: int = 200
    tolerance: float = 1e-8
    pennation: str = "constant_angle"
    jacobian: str = "exact"  # "exact" (CasADi) or "2-point" (finite differences, for bench)
    # scipy least_squares tr_solver: "exact" (SVD of the Jacobian; precise, slow for many
    # residuals), "lsmr", or "auto" (exact up to 1000 residuals)
    trust_region_solver: str = "auto"
    passive_frame_step: int = 4  # passive-trial frames used in the calibration's passive term

    def __post_init__(self):
        for key in self.optimize:
            if key not in VARIABLES:
                raise SettingsError(f"MTP: unknown design variable '{key}' "
                                    f"(known: {', '.join(VARIABLES)})")
        self.optimize = {v: bool(self.optimize.get(v, True)) for v in VARIABLES}
        self.bounds = {v: tuple(self.bounds.get(v, DEFAULT_BOUNDS[v])) for v in VARIABLES}
        self.initial = {v: self.initial.get(v, DEFAULT_INITIAL[v]) for v in VARIABLES}
        if self.bounds["electromechanical_delay"][0] < 0:
            raise SettingsError("MTP: electromechanical delays must be >= 0 (lower bound "
                                f"{self.bounds['electromechanical_delay'][0]})")
        for v, (lo, hi) in self.bounds.items():
            if not lo < hi:
                raise SettingsError(f"MTP: bounds of '{v}' must satisfy lower < upper, got "
                                    f"({lo}, {hi})")
        terms = default_cost_terms()
        for key, term in self.cost_terms.items():
            if key not in terms:
                raise SettingsError(f"MTP: unknown cost term '{key}' "
                                    f"(known: {', '.join(terms)})")
            if isinstance(term, dict):
                term = CostTerm(**term)
            if term.allowable_error <= 0:
                raise SettingsError(f"MTP: cost term '{key}': allowable_error must be > 0")
            terms[key] = term
        self.cost_terms = terms
        if self.trust_region_solver not in ("auto", "exact", "lsmr"):
            raise SettingsError("MTP: trust_region_solver must be 'auto', 'exact' or 'lsmr', "
                                f"got {self.trust_region_solver!r}")
        if self.jacobian not in ("exact", "2-point"):
            raise SettingsError("MTP: jacobian must be 'exact' or '2-point', got "
                                f"{self.jacobian!r}")
        if self.n_synergies < 1:
            raise SettingsError(f"MTP: n_synergies must be >= 1, got {self.n_synergies}")


# ================================================================== trials
@dataclass
class MTPTrial:
    """One EMG-driven trial: cycle geometry and moments plus EMG with a time margin.

    ``time`` (n,) s, uniform; ``muscle_tendon_lengths``/``_velocities`` (n, m) m, m/s;
    ``moment_arms`` (n, m, c) m; ``joint_moments`` (n, c) N m (inverse dynamics);
    ``emg`` (n_emg, n_channels) on ``emg_time`` (s), which must cover ``time``.
    """

    name: str
    time: np.ndarray
    muscles: list
    coordinates: list
    muscle_tendon_lengths: np.ndarray
    muscle_tendon_velocities: np.ndarray
    moment_arms: np.ndarray
    joint_moments: np.ndarray
    emg_time: np.ndarray
    emg: np.ndarray
    emg_channels: list

    def __post_init__(self):
        n, m, c = len(self.time), len(self.muscles), len(self.coordinates)
        checks = {"muscle_tendon_lengths": (n, m), "muscle_tendon_velocities": (n, m),
                  "moment_arms": (n, m, c), "joint_moments": (n, c),
                  "emg": (len(self.emg_time), len(self.emg_channels))}
        for key, shape in checks.items():
            value = np.asarray(getattr(self, key), dtype=float)
            if value.shape != shape:
                raise DataError(f"trial '{self.name}': {key} has shape {value.shape}, "
                                f"expected {shape}")
            if not np.isfinite(value).all():
                idx = np.argwhere(~np.isfinite(value))[0]
                raise DataError(f"trial '{self.name}': {key} is not finite at {tuple(idx)}")
            setattr(self, key, value)
        self.time = np.asarray(self.time, float)
        self.emg_time = np.asarray(self.emg_time, float)
        steps = np.diff(self.time)
        if n < 3 or not np.allclose(steps, steps[0], rtol=1e-6, atol=1e-9):
            raise DataError(f"trial '{self.name}': the cycle time must be uniform (>= 3 frames)")
        if self.emg_time[0] > self.time[0] + 1e-9 or self.emg_time[-1] < self.time[-1] - 1e-9:
            raise DataError(f"trial '{self.name}': EMG ({self.emg_time[0]:.3f}-"
                            f"{self.emg_time[-1]:.3f} s) does not cover the cycle "
                            f"({self.time[0]:.3f}-{self.time[-1]:.3f} s)")

    @property
    def time_step(self) -> float:
        return float(self.time[1] - self.time[0])

    def padded_time(self) -> np.ndarray:
        """Uniform frames (cycle spacing) over the EMG time span; the cycle is a slice."""
        dt = self.time_step
        before = int(np.floor((self.time[0] - self.emg_time[0]) / dt + 1e-9))
        after = int(np.floor((self.emg_time[-1] - self.time[-1]) / dt + 1e-9))
        return self.time[0] + dt * np.arange(-before, len(self.time) + after)

    def cycle_slice(self) -> slice:
        dt = self.time_step
        before = int(np.floor((self.time[0] - self.emg_time[0]) / dt + 1e-9))
        return slice(before, before + len(self.time))


Trial = MTPTrial  # old name


@dataclass
class PassiveTrial:
    """A passive trial: muscle-tendon lengths (n, m), moment arms (n, m, c), measured
    passive joint moments (n, c) N m of the relaxed limb moved through a range."""

    name: str
    muscles: list
    coordinates: list
    muscle_tendon_lengths: np.ndarray
    moment_arms: np.ndarray
    joint_moments: np.ndarray


@dataclass
class MTPResult:
    """Calibrated parameters and the model's outputs on the trial.

    ``parameters``: name -> per-muscle array (the six design variables, plus
    ``optimal_fiber_length``, ``tendon_slack_length``, ``max_isometric_force`` in SI);
    ``initial_parameters`` the same before calibration (after length initialization);
    ``model_parameters`` the .osim's Hill parameters; arrays over the cycle ``time``:
    ``activations``, ``excitations``, ``normalized_fiber_lengths`` (n, m),
    ``model_moments``, ``joint_moments`` (n, c) N m; ``rmse``: coordinate -> N m;
    ``at_bounds``: "variable muscle(s): lower|upper" for every design variable at a bound.
    """

    muscles: list
    coordinates: list
    emg_channels: dict
    time: np.ndarray
    parameters: dict
    initial_parameters: dict
    model_parameters: dict
    synergy_weights: dict
    activations: np.ndarray
    excitations: np.ndarray
    normalized_fiber_lengths: np.ndarray
    model_moments: np.ndarray
    joint_moments: np.ndarray
    initial_model_moments: np.ndarray
    rmse: dict
    initial_rmse: dict
    at_bounds: list
    cost: float
    evaluations: int
    wall_time: float
    message: str
    settings: dict = field(default_factory=dict)
    cost_terms: dict = field(default_factory=dict)
    length_initialization: dict = field(default_factory=dict)
    passive: dict = field(default_factory=dict)

    def muscle_parameters(self, model_parameters: MuscleParameters) -> MuscleParameters:
        """The personalized Hill parameters (for downstream phases)."""
        return dataclasses.replace(
            model_parameters.subset(self.muscles),
            optimal_fiber_length=np.asarray(self.parameters["optimal_fiber_length"], float),
            tendon_slack_length=np.asarray(self.parameters["tendon_slack_length"], float),
            max_isometric_force=np.asarray(self.parameters["max_isometric_force"], float),
        )

    # ---------------------------------------------------------------- files
    def save(self, folder, model_path=None, model_name=None) -> Path:
        """Write ``activations.sto``, ``excitations.sto``, ``model_moments.sto``,
        ``normalized_fiber_lengths.sto``, ``inverse_dynamics_moments.sto``, given the input
        ``model_path`` the personalized model ``<name>_mtp.osim``, and last ``result.json``
        (phase ``mtp``)."""
        from .io import write_storage

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        frames = {
            "activations.sto": (self.activations, self.muscles),
            "excitations.sto": (self.excitations, self.muscles),
            "normalized_fiber_lengths.sto": (self.normalized_fiber_lengths, self.muscles),
            "model_moments.sto": (self.model_moments, self.coordinates),
            "inverse_dynamics_moments.sto": (self.joint_moments, self.coordinates),
        }
        for name, (values, columns) in frames.items():
            df = pd.DataFrame(np.asarray(values), index=pd.Index(self.time, name="time"),
                              columns=list(columns))
            write_storage(folder / name, df)
        data = {k: jsonable(getattr(self, k)) for k in (
            "muscles", "coordinates", "emg_channels", "parameters", "initial_parameters",
            "model_parameters", "synergy_weights", "rmse", "initial_rmse", "at_bounds",
            "cost", "evaluations", "wall_time", "message", "settings", "cost_terms",
            "length_initialization", "passive")}
        data["initial_model_moments"] = np.asarray(self.initial_model_moments).tolist()
        data["units"] = {"electromechanical_delay": "s", "activation_time_constant": "s",
                         "optimal_fiber_length": "m", "tendon_slack_length": "m",
                         "max_isometric_force": "N", "rmse": "N m"}
        if model_path is not None:
            model_path = Path(model_path)
            name = model_name or f"{model_path.stem}_mtp.osim"
            out = folder / name
            write_personalized_model(model_path, out, self.muscles, self.parameters)
            data["personalized_model"] = name
        return results.write_metadata(folder, "mtp", data)

    @classmethod
    def load(cls, folder) -> "MTPResult":
        """Read a result written by :meth:`save` (or a folder with the older
        ``personalization.json``); DataError naming a missing, foreign or corrupt folder."""
        data = results.read_metadata(folder, "mtp", "MTP result")
        frames = {k: results.read_table(folder, f"{k}.sto", "MTP result") for k in (
            "activations", "excitations", "normalized_fiber_lengths", "model_moments",
            "inverse_dynamics_moments")}
        arr = lambda d: {k: np.asarray(v, float) for k, v in d.items()}  # noqa: E731
        return cls(
            muscles=data["muscles"], coordinates=data["coordinates"],
            emg_channels=data["emg_channels"],
            time=frames["model_moments"].index.to_numpy(float),
            parameters=arr(data["parameters"]),
            initial_parameters=arr(data["initial_parameters"]),
            model_parameters=arr(data["model_parameters"]),
            synergy_weights=data["synergy_weights"],
            activations=frames["activations"][data["muscles"]].to_numpy(float),
            excitations=frames["excitations"][data["muscles"]].to_numpy(float),
            normalized_fiber_lengths=frames["normalized_fiber_lengths"][
                data["muscles"]].to_numpy(float),
            model_moments=frames["model_moments"][data["coordinates"]].to_numpy(float),
            joint_moments=frames["inverse_dynamics_moments"][data["coordinates"]].to_numpy(float),
            initial_model_moments=np.asarray(data["initial_model_moments"], float),
            rmse=data["rmse"], initial_rmse=data["initial_rmse"], at_bounds=data["at_bounds"],
            cost=data["cost"], evaluations=data["evaluations"], wall_time=data["wall_time"],
            message=data["message"], settings=data["settings"],
            cost_terms=data.get("cost_terms", {}),
            length_initialization=data.get("length_initialization", {}),
            passive=data.get("passive", {}),
        )


def jsonable(value):
    """``value`` with numpy arrays and scalars as lists and numbers (for JSON)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_personalized_model(model_path, out_path, muscles, parameters) -> Path:
    """Copy of ``model_path`` with the muscles' optimal fibre lengths, tendon slack lengths
    and maximum isometric forces replaced (OpenSim writes it; the copy is reloaded to check)."""
    from .opensim_bridge import call

    values = {name: {k: float(parameters[k][i]) for k in (
        "optimal_fiber_length", "tendon_slack_length", "max_isometric_force")}
        for i, name in enumerate(muscles)}
    call("mtp.write_muscle_parameters", str(Path(model_path).resolve()),
         str(Path(out_path).resolve()), values)
    return Path(out_path)
