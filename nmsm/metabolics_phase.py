"""The metabolic-cost phase from files (``nmsm metabolics settings.toml``).

Reads a model (muscle parameters, body mass), optional calibrated parameters (NMSM
Pipeline ``.osimx`` or an nmsm MTP results folder), muscle geometry over one cycle (OpenSim
MuscleAnalysis output, or a :mod:`nmsm.surrogate` surrogate with the kinematics), and
activations (a ``.sto`` file, or estimated by static optimization from inverse-dynamics
moments), then evaluates the energy models of :mod:`nmsm.metabolics` (U03, U10, B04) with
:func:`nmsm.metabolics.cost_of_transport_by_model` and writes

- ``summary.csv`` and ``result.json`` (:mod:`nmsm.results`, phase ``metabolics``; read it
  back with :func:`read_result`): per model the muscles' energy (J, one set of modelled
  muscles), the basal energy (J), the metabolic cost of the cycle (``legs`` x
  ``mass_scale`` x muscles + basal, J), the gross and net cost of transport (J/kg/m) and
  the mean activation; the JSON also records every input file and option, the body mass
  (kg) and the distance (m),
- ``per_muscle_energy.csv``: energy of every muscle (J) and of each heat/work component,
  per model (not multiplied by ``legs``),
- ``<model>_rates.sto``: per-muscle rates (W), their sum, the basal rate and the
  whole-body rate per frame,
- ``activations.sto``: the activations used (and ``excitations.sto`` when they differ),
- ``log.txt``.

All inputs are read and checked before anything but the log is written, so a bad input
leaves no partial results; ``result.json`` is written last. The energy-minimizing static
optimization checkpoints its frame solves (``metabolics_checkpoint.npz``): a killed run
resumes after the last stored frame. The phase's entry point is
:func:`run_settings` (``nmsm metabolics``). Units: SI (m, m/s, N, N m, s, kg, J, W, Pa), activations 0-1.
"""
from __future__ import annotations

import time as _time
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import DataError, ModelError, SettingsError

#: Phase name in the metadata of a results folder (``result.json``, :mod:`nmsm.results`).
PHASE = "metabolics"
SO_MODES = ("sum_of_squares", "elastic", "min_energy")
TENDON_MODES = ("rigid", "elastic")
#: Activations may leave 0-1 by this much (round-off of the writing program); they are
#: clipped to 0-1. Anything further out is an error.
ACTIVATION_ROUND_OFF = 1e-6
#: Times of two files count as the same frames within this tolerance (s).
TIME_TOLERANCE = 1e-6

SETTINGS_TEMPLATE = """
# nmsm metabolics: muscle metabolic energy and cost of transport of one cycle
# Paths are relative to this file. Units: SI (m, m/s, N m, s, kg, J, W, Pa), activations 0-1.

model = ""                  # .osim: muscle names and Hill parameters, and the body mass (sum of its bodies)
muscle_parameters = ""      # calibrated parameters: NMSM Pipeline .osimx or an nmsm MTP results folder ("" = the model's)
muscles = []                # muscles to evaluate ([] = those of the activations file, else every model muscle with geometry)
muscle_analysis = ""        # folder with OpenSim MuscleAnalysis files <trial>_Length/_Velocity/_MomentArm_<coordinate>.sto
trial = "gait_1"            # file prefix of the trial in muscle_analysis
surrogate = ""              # instead of muscle_analysis: a muscle-geometry surrogate (surrogate.json of 'nmsm surrogate')
kinematics = ""             # with surrogate: .sto/.mot joint angles of the cycle (e.g. inverse kinematics)
activations = ""            # .sto of the activations (0-1) on the geometry's frames ("" = estimate them by static optimization)
excitations = ""            # .sto of the excitations (0-1) on the same frames ("" = equal to the activations)
static_optimization = "sum_of_squares"   # when activations = "": sum_of_squares (QP per frame), elastic (elastic tendons, one NLP), min_energy (minimize energy_model)
energy_model = "U10"        # with static_optimization = "min_energy": the model whose energy is minimized (U03, U10, B04)
inverse_dynamics = ""       # with static optimization: .sto of joint moments (<coordinate>_moment columns), N m
coordinates = ["hip_flexion_r", "knee_angle_r", "ankle_angle_r"]   # with static optimization: moments to reproduce
reserve_optimal_moment = 0.01   # with static optimization: reserve actuator scale, N m (small = expensive reserves)
tendon = "rigid"            # fibre states fed to the energy models: rigid or elastic tendons
models = ["U03", "U10", "B04"]   # Umberger 2003, Umberger et al. 2010, Bhargava et al. 2004
speed = 0.0                 # walking speed, m/s (e.g. the treadmill belt): distance = speed x cycle duration
distance = 0.0              # or the distance travelled in the cycle, m (exactly one of speed and distance > 0)
body_mass = 0.0             # kg (0 = the model's)
legs = 2.0                  # the muscles' energy is multiplied by this: 2 for a one-leg model standing for both legs, 1 for a two-leg model
mass_scale = 1.0            # and by this: (muscle mass of the leg) / (mass of the modelled muscles) when unmodelled muscles should count alike
specific_tension = 600000.0 # Pa, for muscle mass = F_max / specific_tension x 1059.7 kg/m^3 x l_opt (use the one the F_max were made with)
results_dir = "metabolics_results"

[slow_twitch]
# per-muscle slow-twitch fraction (0-1) overriding nmsm.metabolics.SLOW_TWITCH_FRACTIONS, e.g. soleus_r = 0.7
"""


def _frames_match(t_file, t_frames) -> bool:
    return len(t_file) == len(t_frames) and bool(
        np.allclose(t_file, t_frames, rtol=0.0, atol=TIME_TOLERANCE))


def _frames_error(path, t_file, t_frames, what):
    return DataError(
        f"frames do not match the {what}: {len(t_file)} frames at "
        f"{t_file[0]:.4f}-{t_file[-1]:.4f} s, the {what} has {len(t_frames)} frames at "
        f"{t_frames[0]:.4f}-{t_frames[-1]:.4f} s", path=path)


def read_activation_file(path, muscles, model_muscles, time=None, what="activations"):
    """Activations (or excitations) of ``muscles`` from a ``.sto`` (frames x muscles, 0-1).

    Raises DataError naming the file and column for a muscle the model does not have, a
    muscle of ``muscles`` missing from the file, a NaN (with its row) or a value outside
    0-1 by more than :data:`ACTIVATION_ROUND_OFF` (with its row), and, with ``time``,
    for frames that differ from ``time`` (counts and time ranges). Values within the
    round-off are clipped to 0-1. Returns ``(time (frames,), array (frames, muscles))``.
    """
    from .io import read_storage

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} file not found", path=path)
    table = read_storage(path, allow_nan=True)
    unknown = [c for c in table.columns if c not in model_muscles]
    if unknown:
        raise DataError(f"{what} of a muscle the model does not have (model muscles: "
                        f"{', '.join(model_muscles)})", path=path, column=unknown[0])
    missing = [m for m in muscles if m not in table.columns]
    if missing:
        raise DataError(f"no {what} for muscle(s) {', '.join(missing)}", path=path,
                        column=missing[0])
    t = table.index.to_numpy(float)
    if time is not None and not _frames_match(t, time):
        raise _frames_error(path, t, time, "geometry")
    values = table[list(muscles)].to_numpy(float)
    for j, name in enumerate(muscles):
        col = values[:, j]
        bad = ~np.isfinite(col)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DataError(f"{what}: not a number at time {t[row]:.4f} s (row {row})",
                            path=path, column=name)
        out = (col < -ACTIVATION_ROUND_OFF) | (col > 1.0 + ACTIVATION_ROUND_OFF)
        if out.any():
            row = int(np.flatnonzero(out)[0])
            raise DataError(f"{what} {col[row]:.6g} outside 0-1 at time {t[row]:.4f} s "
                            f"(row {row}; {int(out.sum())} values in all)", path=path,
                            column=name)
    return t, np.clip(values, 0.0, 1.0)


def _check_settings(settings, src) -> dict:
    """Option checks that need no file: SettingsError naming the key."""
    from .metabolics import MODELS

    models = settings["models"]
    if not models:
        raise SettingsError(f"{src}: setting 'models' is empty (use some of {', '.join(MODELS)})")
    for key in models:
        if key not in MODELS:
            raise SettingsError(f"{src}: setting 'models': unknown model '{key}' "
                                f"(known: {', '.join(MODELS)})")
    if len(set(models)) != len(models):
        raise SettingsError(f"{src}: setting 'models' lists a model twice: {models}")
    if settings["tendon"] not in TENDON_MODES:
        raise SettingsError(f"{src}: setting 'tendon' = '{settings['tendon']}' is unknown "
                            f"(use {' or '.join(TENDON_MODES)})")
    if settings["static_optimization"] not in SO_MODES:
        raise SettingsError(f"{src}: setting 'static_optimization' = "
                            f"'{settings['static_optimization']}' is unknown (use one of "
                            f"{', '.join(SO_MODES)})")
    if settings["energy_model"] not in MODELS:
        raise SettingsError(f"{src}: setting 'energy_model' = '{settings['energy_model']}' is "
                            f"unknown (known: {', '.join(MODELS)})")
    speed, distance = float(settings["speed"]), float(settings["distance"])
    if speed < 0 or distance < 0 or (speed > 0) == (distance > 0):
        raise SettingsError(f"{src}: settings 'speed' ({speed} m/s) and 'distance' "
                            f"({distance} m): exactly one must be > 0, the other 0")
    for key in ("legs", "mass_scale", "specific_tension", "reserve_optimal_moment"):
        if not float(settings[key]) > 0:
            raise SettingsError(f"{src}: setting '{key}' must be > 0, got {settings[key]}")
    if float(settings["body_mass"]) < 0:
        raise SettingsError(f"{src}: setting 'body_mass' must be >= 0 (0 = the model's)")
    for muscle_name, value in settings["slow_twitch"].items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
            raise SettingsError(f"{src}: setting 'slow_twitch.{muscle_name}' must be a number "
                                f"in 0-1, got {value!r}")
    if settings["surrogate"] and settings["muscle_analysis"]:
        raise SettingsError(f"{src}: give either 'muscle_analysis' or 'surrogate', not both")
    if not settings["surrogate"] and not settings["muscle_analysis"]:
        raise SettingsError(f"{src}: setting 'muscle_analysis' (or 'surrogate' with "
                            "'kinematics') is needed for the muscle geometry")
    return {"models": list(models), "speed": speed, "distance": distance}


def _geometry(settings, model, muscles_wanted, frames_time, coordinates, model_muscles, log):
    """Muscle-tendon lengths, velocities (frames, muscles) and moment arms (frames,
    muscles, coordinates) with the frames' time; from MuscleAnalysis or a surrogate."""
    from .io import on_frames, pick_columns, read_table
    from .ncp_data import surrogate_geometry
    from .settings import resolve_path

    if settings["surrogate"]:
        surrogate = resolve_path(settings, "surrogate")
        kinematics = resolve_path(settings, "kinematics")
        if frames_time is None:
            raise SettingsError(f"{settings.get('_settings_path', 'settings')}: with a surrogate "
                                "the frames come from the activations or the inverse dynamics")
        geo = surrogate_geometry(surrogate, kinematics, model, frames_time, coordinates)
        available = geo["muscles"]
        where = f"surrogate {surrogate}"
        muscles = muscles_wanted or [m for m in model_muscles if m in available]
        missing = [m for m in muscles if m not in available]
        if missing:
            raise DataError(f"no geometry for muscle(s) {', '.join(missing)} in {where}")
        cols = [available.index(m) for m in muscles]
        log.info("geometry: %s, kinematics %s", surrogate, kinematics)
        return (frames_time, muscles, geo["lengths"][:, cols], geo["velocities"][:, cols],
                geo["moment_arms"][:, cols, :], {"surrogate": str(surrogate),
                                                 "kinematics": str(kinematics)})
    folder = resolve_path(settings, "muscle_analysis")
    trial = settings["trial"]
    length_path = folder / f"{trial}_Length.sto"
    lengths = read_table(length_path)
    time = lengths.index.to_numpy(float)
    muscles = muscles_wanted or [m for m in model_muscles if m in lengths.columns]
    if not muscles:
        raise DataError(f"no muscle of the model has geometry in {length_path}")
    velocity_path = folder / f"{trial}_Velocity.sto"
    velocities = read_table(velocity_path)
    if not _frames_match(velocities.index.to_numpy(float), time):
        raise _frames_error(velocity_path, velocities.index.to_numpy(float), time,
                            f"length file {length_path}")
    arms = []
    for c in coordinates:
        arm_path = folder / f"{trial}_MomentArm_{c}.sto"
        table = read_table(arm_path)
        arms.append(pick_columns(on_frames(table, time, arm_path), muscles, arm_path))
    arm_values = np.stack(arms, axis=2) if arms else np.zeros((len(time), len(muscles), 0))
    log.info("geometry: MuscleAnalysis %s, trial %s: %d frames, %.3f-%.3f s",
             folder, trial, len(time), time[0], time[-1])
    return (time, muscles, pick_columns(lengths, muscles, length_path),
            pick_columns(velocities, muscles, velocity_path), arm_values,
            {"muscle_analysis": str(folder), "trial": trial})


def _muscle_parameters(settings, model, muscles):
    from .muscle import MuscleParameters
    from .ncp_data import read_mtp_parameters
    from .reference_files import read_osimx_parameters
    from .settings import resolve_path

    params = MuscleParameters.from_osim(model, muscles)
    if not settings["muscle_parameters"]:
        return params, str(model)
    source = resolve_path(settings, "muscle_parameters")
    if source.suffix.lower() == ".osimx":
        return read_osimx_parameters(source, params), str(source)
    return read_mtp_parameters(source, params), str(source)


def _estimate_activations(settings, mode, time, lmt, vmt, arms, params, coordinates, moments,
                          specific_tension, slow_twitch, log, checkpoint=None):
    """Static optimization of ``mode``; returns (activations, fibre states or None, record)."""
    from . import metabolics as M
    from . import static_optimization as so

    r_opt = float(settings["reserve_optimal_moment"])
    t0 = _time.perf_counter()
    if mode == "sum_of_squares":
        result = so.static_optimization(time, lmt, vmt, arms, moments, params, coordinates,
                                        reserve_optimal_moment=r_opt)
        fibres = None
    elif mode == "elastic":
        result = so.elastic_static_optimization(time, lmt, vmt, arms, moments, params,
                                                coordinates, reserve_optimal_moment=r_opt,
                                                logger=log)
        fibres = result.fiber_states
    else:
        mp = M.MetabolicParameters.from_muscles(
            params.names, params.max_isometric_force, params.optimal_fiber_length,
            params.max_contraction_velocity, slow_twitch, specific_tension=specific_tension)
        result = so.energy_static_optimization(time, lmt, vmt, arms, moments, params, mp,
                                               settings["energy_model"], coordinates,
                                               reserve_optimal_moment=r_opt, logger=log,
                                               checkpoint=checkpoint)
        fibres = None
    seconds = _time.perf_counter() - t0
    reserve = np.abs(result.reserve_moment).max(axis=0)
    log.info("static optimization (%s): %.1f s; max |reserve| %s N m", mode, seconds,
             ", ".join(f"{c} {r:.3g}" for c, r in zip(coordinates, reserve)))
    record = {"mode": mode, "seconds": seconds, "coordinates": list(coordinates),
              "reserve_optimal_moment": r_opt,
              "max_abs_reserve_moment": dict(zip(coordinates, reserve.tolist())),
              "moment_rmse": dict(zip(coordinates, np.sqrt(np.mean(
                  result.moment_error ** 2, axis=0)).tolist()))}
    if mode == "min_energy":
        record["energy_model"] = settings["energy_model"]
    return result.activation, fibres, record


def _csv(path, frame: pd.DataFrame):
    from .runtime import atomic_write

    with atomic_write(path) as fh:
        frame.to_csv(fh)


def run_settings(settings: dict, settings_path=None) -> dict:
    """Run the metabolic-cost phase from a settings dict (see :data:`SETTINGS_TEMPLATE`).

    Returns ``{"summary": DataFrame (one row per model), "per_muscle": DataFrame,
    "results": {model: (cycle summary, MetabolicRates)}, "activations": array,
    "excitations": array, "time": array, "muscles": list, "record": dict}`` and writes the
    files listed in the module docstring into ``results_dir``.
    """
    from . import io
    from . import metabolics as M
    from .io import on_frames, pick_columns, read_table
    from .opensim_bridge import call
    from .results import write_metadata
    from .runtime import Checkpoint, phase_logger
    from .settings import resolve_path, with_defaults

    settings = with_defaults(settings, SETTINGS_TEMPLATE, settings_path)
    src = settings.get("_settings_path", "settings")
    checked = _check_settings(settings, src)
    log = phase_logger("metabolics")  # console only until every input has been read
    t_start = _time.perf_counter()

    model = resolve_path(settings, "model")
    info = call("model_info", str(model))
    model_muscles = [m["name"] for m in info["muscles"]]
    body_mass = float(settings["body_mass"]) or float(sum(b["mass"] for b in info["bodies"]))
    if not body_mass > 0:
        raise ModelError(f"{model}: the bodies have no mass; give 'body_mass' in {src}")
    unknown = [m for m in settings["muscles"] if m not in model_muscles]
    if unknown:
        raise SettingsError(f"{src}: setting 'muscles': the model {model} has no muscle(s) "
                            f"{', '.join(unknown)}")
    muscles_wanted = list(settings["muscles"])
    activation_path = resolve_path(settings, "activations") if settings["activations"] else None
    so_mode = None if activation_path else settings["static_optimization"]
    if activation_path is not None and not muscles_wanted:
        # the muscles of the activations file (each must be a model muscle)
        from .io import read_storage

        if not activation_path.is_file():
            raise DataError("activations file not found", path=activation_path)
        columns = list(read_storage(activation_path, allow_nan=True).columns)
        bad = [c for c in columns if c not in model_muscles]
        if bad:
            raise DataError("activations of a muscle the model does not have (model muscles: "
                            f"{', '.join(model_muscles)})", path=activation_path, column=bad[0])
        muscles_wanted = [m for m in model_muscles if m in columns]
    coordinates = list(settings["coordinates"]) if so_mode else []
    inverse = inverse_path = None
    if so_mode:
        if not coordinates:
            raise SettingsError(f"{src}: setting 'coordinates' is empty; static optimization "
                                "needs the moments to reproduce")
        inverse_path = resolve_path(settings, "inverse_dynamics")
        inverse = read_table(inverse_path)
    # frames: the geometry's (MuscleAnalysis), or with a surrogate the activations' / ID's
    frames_time = None
    if settings["surrogate"]:
        if activation_path is not None:
            frames_time = io.read_storage(activation_path, allow_nan=True).index.to_numpy(float)
        else:
            frames_time = inverse.index.to_numpy(float)
    time, muscles, lmt, vmt, arms, geometry_record = _geometry(
        settings, model, muscles_wanted, frames_time, coordinates, model_muscles, log)
    if len(time) < 2 or np.any(np.diff(time) <= 0):
        raise DataError(f"the geometry's time must increase over at least 2 frames "
                        f"({len(time)} frames)")
    for label, values in (("muscle-tendon length", lmt), ("muscle-tendon velocity", vmt),
                          ("moment arm", arms)):
        bad = ~np.isfinite(values)
        if bad.any():
            row, col = np.argwhere(bad)[0][:2]
            raise DataError(f"{label} is not a number at time {time[row]:.4f} s (row {row})",
                            column=muscles[col])
    overrides = {m: float(v) for m, v in settings["slow_twitch"].items()}
    extra = [m for m in overrides if m not in muscles]
    if extra:
        raise SettingsError(f"{src}: setting 'slow_twitch': muscle(s) {', '.join(extra)} are "
                            f"not evaluated (muscles: {', '.join(muscles)})")
    params, parameter_source = _muscle_parameters(settings, model, muscles)
    specific_tension = float(settings["specific_tension"])
    fibres = None
    so_record = None
    if activation_path is not None:
        _, activation = read_activation_file(activation_path, muscles, model_muscles, time)
    else:
        moments = pick_columns(on_frames(inverse, time, inverse_path), coordinates, inverse_path,
                        suffixes=("_moment", ""))
        bad = ~np.isfinite(moments)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise DataError(f"inverse-dynamics moment is not a number at time {time[row]:.4f} s "
                            f"(row {row})", path=inverse_path, column=coordinates[col])
    if settings["excitations"]:
        excitation_path = resolve_path(settings, "excitations")
        _, excitation = read_activation_file(excitation_path, muscles, model_muscles, time,
                                             what="excitations")
    else:
        excitation_path = None
    duration = float(time[-1] - time[0])
    distance = checked["distance"] or checked["speed"] * duration

    # every input is read and checked: from here on the results folder is used
    results = resolve_path(settings, "results_dir", must_exist=False)
    log = phase_logger("metabolics", results)
    log.info("metabolics: %d muscles (%s), %d frames %.3f-%.3f s, body mass %.2f kg, "
             "distance %.3f m, legs %g", len(muscles), ", ".join(muscles), len(time), time[0],
             time[-1], body_mass, distance, float(settings["legs"]))
    # the energy-minimizing static optimization (frame by frame) checkpoints its frames
    checkpoint = Checkpoint(results, "metabolics_checkpoint", log)
    if so_mode:
        activation, fibres, so_record = _estimate_activations(
            settings, so_mode, time, lmt, vmt, arms, params, coordinates, moments,
            specific_tension, overrides or None, log, checkpoint)
    if excitation_path is None:
        excitation = activation
    state = None
    if settings["tendon"] == "elastic" and fibres is not None:
        # the elastic static optimization's own fibre states
        state = M.MuscleState(activation, excitation, fibres.normalized_fiber_length,
                              fibres.fiber_velocity, fibres.active_fiber_force,
                              fibres.passive_fiber_force, fibres.active_force_length_multiplier)
    by_model = M.cost_of_transport_by_model(
        time, activation, excitation, lmt, vmt, params, body_mass, distance,
        legs=float(settings["legs"]), mass_scale=float(settings["mass_scale"]),
        specific_tension=specific_tension, slow_twitch=overrides or None,
        models={k: M.MODELS[k] for k in checked["models"]},
        tendon=settings["tendon"], muscle_state=state)
    factor = float(settings["legs"]) * float(settings["mass_scale"])
    rows, muscle_rows, per_model = [], [], {}
    for key, (s, rates) in by_model.items():
        row = {"model": key, "energy_muscles_J": s["energy_muscles"],
               "energy_basal_J": s["energy_basal"],
               "metabolic_cost_J": factor * s["energy_muscles"] + s["energy_basal"],
               "cot_gross": s["cot_estimate"], "cot_net": s["cot_net"],
               "cot_muscles": s["cot_muscles"], "mean_activation": float(activation.mean())}
        rows.append(row)
        per_model[key] = {**row, "name": rates.model}
        energy = M.metabolic_cost(time, rates.per_muscle)
        components = {c: M.metabolic_cost(time, v) for c, v in rates.components.items()}
        for j, m in enumerate(muscles):
            muscle_rows.append({"model": key, "muscle": m, "energy_J": float(energy[j]),
                                **{f"{c}_J": float(v[j]) for c, v in components.items()}})
        log.info("%s: muscles %.1f J, basal %.1f J, gross CoT %.3f J/kg/m, net %.3f J/kg/m",
                 key, s["energy_muscles"], s["energy_basal"], s["cot_estimate"], s["cot_net"])
    summary = pd.DataFrame(rows).set_index("model")
    per_muscle = pd.DataFrame(muscle_rows).set_index(["model", "muscle"])
    mp = M.MetabolicParameters.from_muscles(params.names, params.max_isometric_force,
                                            params.optimal_fiber_length,
                                            params.max_contraction_velocity,
                                            overrides or None, specific_tension=specific_tension)
    record = {
        "files": {"settings": src, "model": str(model), "muscle_parameters": parameter_source,
                  "activations": str(activation_path) if activation_path else None,
                  "excitations": str(excitation_path) if excitation_path else None,
                  "inverse_dynamics": str(inverse_path) if inverse_path else None,
                  **geometry_record},
        "options": {"activation_source": "file" if activation_path else
                    f"static optimization ({so_mode})",
                    "excitation_source": "file" if excitation_path else "equal to activations",
                    "tendon": settings["tendon"], "models": checked["models"],
                    "legs": float(settings["legs"]), "mass_scale": float(settings["mass_scale"]),
                    "specific_tension_Pa": specific_tension,
                    "slow_twitch_overrides": overrides},
        "body_mass_kg": body_mass, "distance_m": distance, "speed_m_per_s": checked["speed"],
        "cycle_duration_s": duration, "frames": len(time),
        "time_range_s": [float(time[0]), float(time[-1])], "muscles": muscles,
        "muscle_mass_kg": dict(zip(muscles, mp.mass.tolist())),
        "slow_twitch_fraction": dict(zip(muscles, mp.slow_twitch_fraction.tolist())),
        "static_optimization": so_record,
    }
    index = pd.Index(time, name="time")
    io.write_storage(results / "activations.sto",
                     pd.DataFrame(activation, index=index, columns=muscles), name="activations")
    if excitation_path is not None:
        io.write_storage(results / "excitations.sto",
                         pd.DataFrame(excitation, index=index, columns=muscles),
                         name="excitations")
    for key, (s, rates) in by_model.items():
        table = pd.DataFrame(rates.per_muscle, index=index, columns=muscles)
        table["muscles"] = rates.per_muscle.sum(axis=1)
        table["basal"] = rates.basal
        table["whole_body"] = factor * table["muscles"] + rates.basal
        io.write_storage(results / f"{key}_rates.sto", table, name=f"{key}_rates")
    _csv(results / "per_muscle_energy.csv", per_muscle)
    _csv(results / "summary.csv", summary)
    write_metadata(results, PHASE, {"models": per_model, "inputs": record})
    checkpoint.clear()
    log.info("metabolics done in %.1f s: results in %s", _time.perf_counter() - t_start, results)
    return {"summary": summary, "per_muscle": per_muscle, "results": by_model,
            "activations": activation, "excitations": excitation, "time": time,
            "muscles": muscles, "record": record}


def read_result(folder) -> dict:
    """The record of a metabolics results folder: ``{"models": {model: summary row},
    "inputs": files, options, body mass, distance, ...}`` (also of a folder of an earlier
    nmsm, with ``metabolics.json``). DataError naming the folder or file when it is
    missing, corrupt or holds another phase's result."""
    from .results import read_metadata

    return read_metadata(folder, PHASE, "metabolics result", legacy="metabolics.json")
