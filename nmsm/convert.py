"""``nmsm convert``: the NMSM Pipeline's files into nmsm's and back.

- :func:`convert_settings`: a reference ``JointModelPersonalizationTool``,
  ``MuscleTendonPersonalizationTool``, ``NeuralControlPersonalizationTool`` or
  ``GroundContactPersonalizationTool`` settings file (.xml) as the nmsm settings file of the
  same phase (TOML; one per enabled contact surface for GCP), with every element that has
  no counterpart in nmsm named (``unmapped``) in the result and in the file's header;
- :func:`osimx_from_results`: nmsm MTP, NCP and GCP results folders as one
  :class:`~nmsm.reference_files.Osimx` (write it with
  :func:`~nmsm.reference_files.write_osimx`), which the reference pipeline reads.

Paths in the XML are relative to its folder (the reference runs from there); the TOML
paths are rewritten relative to the TOML file. Values keep the reference's units except
where the reference uses others than nmsm (MTP delays in 0.1 s).
"""
from __future__ import annotations

import argparse
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from .errors import DataError, NmsmError, SettingsError
from .io import read_xml
from .reference_files import Osimx, OsimxContactSurface, OsimxSpring, read_osimx
from .runtime import atomic_write

#: reference tool element -> nmsm phase
TOOLS = {"JointModelPersonalizationTool": "jmp", "MuscleTendonPersonalizationTool": "mtp",
         "NeuralControlPersonalizationTool": "ncp", "GroundContactPersonalizationTool": "gcp"}


@dataclass
class Converted:
    """One nmsm settings file converted from a reference settings file: ``settings``
    (the keys that differ from or complete the template), ``unmapped`` (element path =
    value, for every element without a counterpart), ``notes`` (decisions to check),
    ``suffix`` (``""``, or the contact surface's name for GCP)."""
    phase: str
    settings: dict
    unmapped: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    suffix: str = ""


class _Reader:
    """Reads elements of one XML tool and remembers which it used."""

    def __init__(self, path: Path, tool):
        self.path, self.tool, self.used, self.notes = path, tool, set(), []
        self.parent = {c: p for p in tool.iter() for c in p}

    def label(self, e) -> str:
        parts = []
        while e is not None and e is not self.tool:
            name = e.get("name")
            if e.tag == "RCNLCostTerm":
                name = (e.findtext("type") or "").strip()
            elif e.tag in ("GCPTask", "MTPTask") and e.find("index") is not None:
                name = e.findtext("index").strip()
            parts.append(f"{e.tag}[{name}]" if name else e.tag)
            e = self.parent.get(e)
        return "/".join(reversed(parts))

    def find(self, parent, tag):
        e = parent.find(tag)
        if e is not None:
            self.used.add(e)
        return e

    def text(self, parent, tag, default=None):
        e = self.find(parent, tag)
        if e is None or e.text is None or not e.text.strip():
            return default
        return e.text.strip()

    def words(self, parent, tag):
        return (self.text(parent, tag) or "").split()

    def flag(self, parent, tag, default=None):
        value = self.text(parent, tag)
        if value is None:
            return default
        if value.lower() not in ("true", "false"):
            raise SettingsError(f"{self.path}: {self.label(parent)}/{tag}: '{value}' is not "
                                "true or false")
        return value.lower() == "true"

    def number(self, parent, tag, default=None):
        value = self.text(parent, tag)
        if value is None:
            return default
        return self.convert(value, parent, tag)

    def integer(self, parent, tag, default=None):
        value = self.text(parent, tag)
        return default if value is None else self.convert(value, parent, tag, whole=True)

    def numbers(self, parent, tag) -> list:
        return [self.convert(v, parent, tag) for v in self.words(parent, tag)]

    def convert(self, value, parent, tag, whole=False):
        """``value`` (text of ``parent/tag``) as a finite float (an int with ``whole``);
        SettingsError naming the file and element otherwise."""
        text = (value or "").strip()
        try:
            number = float(text)
        except ValueError:
            raise SettingsError(f"{self.path}: {self.label(parent)}/{tag}: '{text}' is not "
                                "a number") from None
        if not math.isfinite(number) or (whole and number != int(number)):
            raise SettingsError(f"{self.path}: {self.label(parent)}/{tag}: '{text}' is not "
                                + ("a whole number" if whole else "a finite number"))
        return int(number) if whole else number

    def cost_terms(self, parent, known: dict):
        """``(kind, term)`` of each cost term of ``parent``'s RCNLCostTermSet whose type is in
        ``known``, each marked read with its type; the others stay unread (reported)."""
        terms = self.find(parent, "RCNLCostTermSet")
        for term in ([] if terms is None else list(terms)):
            kind = (term.findtext("type") or "").strip()
            if kind in known:
                self.used.add(term)
                self.text(term, "type")
                yield kind, term

    def use_all(self, element, note=None):
        """Mark ``element`` and everything inside it as read (``note``: why)."""
        for e in element.iter():
            self.used.add(e)
        if note:
            self.notes.append(f"{self.label(element)}: {note}")

    def unmapped(self) -> list:
        """``path = value`` of every unread element with a value; an unread cost term is
        named once (``.../RCNLCostTerm[type] (enabled|disabled)``)."""
        out = []
        skip = set()
        for e in self.tool.iter():
            if e in self.used or e in skip or e is self.tool:
                continue
            if e.tag == "RCNLCostTerm" and not any(c in self.used for c in e):
                enabled = (e.findtext("is_enabled") or "").strip()
                error = (e.findtext("max_allowable_error") or "").strip()
                out.append(f"{self.label(e)} = {error} "
                           f"({'enabled' if enabled == 'true' else 'disabled'})")
                skip.update(e.iter())
                continue
            if len(e) == 0 and e.text and e.text.strip():
                out.append(f"{self.label(e)} = {e.text.strip()}")
        return out

    def empty(self) -> list:
        """Unread elements without a value (nothing to convert)."""
        return [self.label(e) for e in self.tool.iter() if e not in self.used
                and e is not self.tool and len(e) == 0 and not (e.text or "").strip()]


def _path(reader: _Reader, text, base="."):
    """A reference path (backslashes allowed) relative to the XML's folder, with ``base``
    (its input_directory) in front; returns an absolute Path."""
    text = text.replace("\\", "/")
    p = Path(text)
    if not p.is_absolute():
        p = reader.path.parent / base.replace("\\", "/") / p
    return Path(os.path.normpath(p))


# ---------------------------------------------------------------------------- JMP
def _jmp(r: _Reader) -> list:
    tool = r.tool
    base = r.text(tool, "input_directory", ".")
    out = {}
    model = r.text(tool, "input_model_file")
    if model:
        out["input_model"] = _path(r, model)
    if r.text(tool, "output_model_file"):
        out["output_model"] = Path(r.text(tool, "output_model_file").replace("\\", "/")).name
    if r.number(tool, "accuracy") is not None:
        out["ik_accuracy"] = r.number(tool, "accuracy")
    tasks = []
    task_list = r.find(tool, "JMPTaskList")
    for task in ([] if task_list is None else list(task_list)):
        r.used.add(task)
        if task.tag != "JMPTask":
            continue
        if r.flag(task, "is_enabled", True) is False:
            r.use_all(task, "disabled task, not converted")
            continue
        entry = {"name": task.get("name", f"task {len(tasks) + 1}"),
                 "markers": r.words(task, "marker_names")}
        trial = {}
        marker_file = r.text(task, "marker_file_name")
        if marker_file:
            trial["marker_file"] = _path(r, marker_file, base)
        times = r.words(task, "time_range")
        if times:
            trial["time_range"] = r.numbers(task, "time_range")
        entry["trials"] = [trial]
        joints = {}
        joint_set = r.find(task, "JMPJointSet")
        for joint in ([] if joint_set is None else list(joint_set)):
            r.used.add(joint)
            values, bounds = {}, {"translation_bounds": [], "orientation_bounds": []}
            for frame in ("parent", "child"):
                f = r.find(joint, f"{frame}_frame_transformation")
                if f is None:
                    continue
                for kind in ("translation", "orientation"):
                    flags = [w.lower() == "true" for w in r.words(f, kind)]
                    if flags:
                        values[f"{frame}_{kind}"] = flags
                    bound = r.number(f, f"{kind}_bounds")
                    if bound is not None and any(flags):
                        bounds[f"{kind}_bounds"].append((bound, f))
            for key, found in bounds.items():
                if found:
                    values[key] = found[0][0]
                    for bound, f in found[1:]:
                        if bound != found[0][0]:
                            r.used.discard(f.find(key))
            joints[joint.get("name")] = values
        if joints:
            entry["joints"] = joints
        bodies = {}
        body_set = r.find(task, "JMPBodySet")
        for body in ([] if body_set is None else list(body_set)):
            r.used.add(body)
            values = {}
            if r.flag(body, "scale_body") is not None:
                values["scale"] = r.flag(body, "scale_body")
            moves = r.words(body, "move_markers")
            if moves:
                values["move_markers"] = [w.lower() == "true" for w in moves]
            bodies[body.get("name")] = values
        if bodies:
            entry["bodies"] = bodies
        r.text(task, "index")
        index = r.number(task, "index", len(tasks) + 1)
        tasks.append((index, entry))
    out["tasks"] = [t for _, t in sorted(tasks, key=lambda t: t[0])]
    r.notes.append("orientation_bounds are taken as radians, translation_bounds as metres")
    return [Converted("jmp", out)]


# ---------------------------------------------------------------------------- MTP
#: reference MTP cost term -> (nmsm term, nmsm units per reference unit)
MTP_COST_TERMS = {
    "inverse_dynamics_joint_moment": ("inverse_dynamics_joint_moment", 1.0),
    "passive_joint_moment": ("passive_joint_moment", 1.0),
    "electromechanical_delay": ("electromechanical_delay", 0.1),
    "activation_time_constant": ("activation_time_constant", 1.0),
    "activation_nonlinearity_constant": ("activation_shape_factor", 1.0),
    "optimal_muscle_fiber_length": ("optimal_fiber_length_scale", 1.0),
    "tendon_slack_length": ("tendon_slack_length_scale", 1.0),
    "emg_scale_factor": ("emg_scale", 1.0),
    "normalized_muscle_fiber_length": ("normalized_fiber_length", 1.0),
    "passive_muscle_force": ("passive_muscle_force", 1.0),
    "grouped_normalized_muscle_fiber_length": ("grouped_normalized_fiber_length", 1.0),
    "grouped_emg_scale_factor": ("grouped_emg_scale", 1.0),
    "grouped_electromechanical_delay": ("grouped_electromechanical_delay", 0.1),
    "extrapolated_muscle_activation": ("extrapolated_muscle_activation", 1.0),
    "residual_muscle_activation": ("residual_muscle_excitation", 1.0),
}
MTP_OPTIMIZE = {
    "optimize_electromechanical_delays": "electromechanical_delay",
    "optimize_activation_time_constants": "activation_time_constant",
    "optimize_activation_nonlinearity_constants": "activation_shape_factor",
    "optimize_emg_scale_factors": "emg_scale",
    "optimize_optimal_fiber_lengths": "optimal_fiber_length_scale",
    "optimize_tendon_slack_lengths": "tendon_slack_length_scale",
}


def _mtp_terms(r: _Reader, parent, costs: dict):
    for kind, term in r.cost_terms(parent, MTP_COST_TERMS):
        name, unit = MTP_COST_TERMS[kind]
        entry = {"enabled": bool(r.flag(term, "is_enabled", False))}
        error = r.number(term, "max_allowable_error")
        if error is not None:
            entry["allowable_error"] = error * unit
        center = r.number(term, "error_center")
        if center is not None:
            entry["error_center"] = center * unit
        costs[name] = entry


def _mtp(r: _Reader) -> list:
    tool, out = r.tool, {}
    for tag, key in (("results_directory", "results_dir"), ("input_model_file", "model_file"),
                     ("data_directory", "data_directory")):
        value = r.text(tool, tag)
        if value:
            out[key] = _path(r, value) if key != "results_dir" else value
    for tag, key in (("coordinate_list", "coordinates"),
                     ("collected_emg_channel_muscle_groups", "emg_channels"),
                     ("activation_muscle_groups", "activation_groups"),
                     ("normalized_fiber_length_muscle_groups", "fiber_length_groups")):
        out[key] = r.words(tool, tag)
    if r.number(tool, "max_iterations") is not None:
        out["max_iterations"] = r.integer(tool, "max_iterations")
    if r.number(tool, "step_tolerance") is not None:
        out["tolerance"] = r.number(tool, "step_tolerance")
    missing = r.words(tool, "missing_emg_channel_muscle_groups")
    synergy = r.find(tool, "MTPSynergyExtrapolation")
    costs = {}
    if synergy is not None and r.flag(synergy, "is_enabled", False):
        out["missing_emg_groups"] = missing
        if r.number(synergy, "number_of_synergies") is not None:
            out["n_synergies"] = r.integer(synergy, "number_of_synergies")
        _mtp_terms(r, synergy, costs)
    else:
        out["missing_emg_groups"] = []
        if synergy is not None:
            r.use_all(synergy, "disabled: no synergy extrapolation")
        if missing:
            r.notes.append(f"missing_emg_channel_muscle_groups ({' '.join(missing)}) unused: "
                           "synergy extrapolation is disabled")
    init = r.find(tool, "MuscleTendonLengthInitialization")
    enabled = init is not None and r.flag(init, "is_enabled", False)
    out["initialize_lengths"] = bool(enabled)
    if enabled and r.text(init, "passive_data_input_directory"):
        out["passive_data_directory"] = _path(r, r.text(init, "passive_data_input_directory"))
    elif init is not None and not enabled:
        r.use_all(init, "disabled: no muscle-tendon length initialization")
    tasks = r.find(tool, "MTPTaskList")
    enabled_tasks = [t for t in ([] if tasks is None else list(tasks))
                     if (t.findtext("is_enabled") or "true").strip() == "true"]
    if enabled_tasks:
        task = enabled_tasks[0]
        r.used.add(task)
        r.flag(task, "is_enabled")
        r.text(task, "index")
        out["optimize"] = {key: bool(r.flag(task, tag)) for tag, key in MTP_OPTIMIZE.items()
                           if task.find(tag) is not None}
        _mtp_terms(r, task, costs)
    for task in ([] if tasks is None else list(tasks)):
        if task not in enabled_tasks:
            r.use_all(task, "disabled task, not converted")
    if costs:
        out["cost_terms"] = costs
    return [Converted("mtp", out)]


# ---------------------------------------------------------------------------- NCP
NCP_COST_TERMS = {"moment_tracking": ("moment_tracking", "moment_allowable_error"),
                  "activation_tracking": ("activation_tracking", "activation_allowable_error"),
                  "activation_minimization": ("activation_minimization",
                                              "minimization_allowable_value")}


def _trial_of(data_dir: Path | None, prefixes: list, r: _Reader) -> str:
    if prefixes:
        if len(prefixes) > 1:
            r.notes.append(f"trial_prefixes {prefixes}: nmsm personalizes one trial, the first")
        return prefixes[0]
    trials = sorted(p.stem for p in (data_dir / "IKData").glob("*.sto")) \
        if data_dir is not None and (data_dir / "IKData").is_dir() else []
    if len(trials) > 1:
        r.notes.append(f"the data folder has trials {trials}: nmsm personalizes one, the first")
    if not trials:
        r.notes.append("trial: gait_1 (no IKData folder found to list the trials)")
    return trials[0] if trials else "gait_1"


def _ncp(r: _Reader) -> list:
    tool, out = r.tool, {}
    if r.text(tool, "results_directory"):
        out["results_dir"] = r.text(tool, "results_directory")
    model = r.text(tool, "input_model_file")
    if model:
        out["model"] = _path(r, model)
    if r.text(tool, "input_osimx_file"):
        out["muscle_parameters"] = _path(r, r.text(tool, "input_osimx_file"))
    data = r.text(tool, "data_directory")
    data_dir = _path(r, data) if data else None
    trial = _trial_of(data_dir, r.words(tool, "trial_prefixes"), r)
    out["trial"] = trial
    if data_dir is not None:
        out["inverse_dynamics"] = data_dir / "IDData" / f"{trial}.sto"
        out["muscle_analysis"] = data_dir / "MAData" / trial
    mtp = r.text(tool, "mtp_results_directory")
    if mtp:
        out["activations"] = _path(r, mtp) / "muscleActivations" / f"{trial}_muscleActivations.sto"
    out["coordinates"] = r.words(tool, "coordinate_list")
    if r.number(tool, "v_max_factor") is not None:
        out["max_contraction_velocity_factor"] = r.number(tool, "v_max_factor")
    if r.flag(tool, "enforce_bilateral_symmetry") is not None:
        out["enforce_bilateral_symmetry"] = r.flag(tool, "enforce_bilateral_symmetry")
    init = r.find(tool, "MuscleTendonLengthInitialization")
    if init is not None and not r.flag(init, "is_enabled", False):
        r.use_all(init, "disabled: no muscle-tendon length initialization")
    cost = {}
    for kind, term in r.cost_terms(tool, NCP_COST_TERMS):
        flag, error = NCP_COST_TERMS[kind]
        cost[flag] = bool(r.flag(term, "is_enabled", False))
        if r.number(term, "max_allowable_error") is not None:
            cost[error] = r.number(term, "max_allowable_error")
    if cost:
        out["cost"] = cost
    synergies = r.find(tool, "RCNLSynergySet")
    groups = [] if synergies is None else list(synergies)
    counts = {}
    for group in groups:
        name = (group.findtext("muscle_group_name") or "").strip()
        count = group.findtext("num_synergies")
        if name and count is not None:
            counts[name] = r.convert(count, group, "num_synergies", whole=True)
    if len(set(counts.values())) == 1:
        out["synergy_count"] = next(iter(counts.values()))
        for group in groups:
            r.use_all(group)
        r.used.add(synergies)
        muscles = _model_groups(out.get("model"), list(counts), r)
        if muscles:
            out["synergy_groups"] = muscles
    elif counts:
        r.notes.append("synergy groups with different counts: nmsm uses one count for all")
    return [Converted("ncp", out)]


def _model_groups(model, names, r: _Reader) -> dict:
    """``{group: muscles}`` of the model's ForceSet groups ``names`` (RightLeg, LeftLeg:
    nmsm's default groups by muscle-name suffix when the model is not at hand)."""
    if model is not None and Path(model).is_file():
        from .mtp import read_osim_groups

        groups = read_osim_groups(model)
        found = {n: list(groups[n]) for n in names if n in groups}
        absent = [n for n in names if n not in groups]
        if absent:
            r.notes.append(f"synergy groups {absent}: not groups of the model; nmsm's default "
                           "groups (one per side) are used")
        return found
    r.notes.append(f"synergy groups {names}: the model was not found; nmsm's default groups "
                   "(RightLeg = muscles ending _r, LeftLeg = _l) are used")
    return {}


# ---------------------------------------------------------------------------- GCP
GCP_VARIABLES = {"springConstants": "spring_constants", "dampingFactor": "damping_factor",
                 "dynamicFrictionCoefficient": "dynamic_friction",
                 "viscousFrictionCoefficient": "viscous_friction",
                 "restingSpringLength": "resting_spring_length",
                 "kinematicsBSplineCoefficients": "kinematics"}
GCP_COST_TERMS = ("marker_position", "rotation", "vertical_grf", "horizontal_grf",
                  "ground_reaction_moment", "neighbor_spring_constant")
GCP_INITIAL = ("initial_resting_spring_length", "initial_spring_constant",
               "initial_damping_factor", "initial_dynamic_friction_coefficient",
               "initial_viscous_friction_coefficient", "latching_velocity")
GCP_SURFACE = ("force_columns", "moment_columns", "electrical_center_columns")
GCP_MARKERS = ("toe_marker", "medial_marker", "lateral_marker", "heel_marker",
               "midfoot_superior_marker")


def _gcp_stage(r: _Reader, task) -> dict:
    stage = {"enabled": bool(r.flag(task, "is_enabled", True))}
    r.text(task, "index")
    for tag, key in GCP_VARIABLES.items():
        if task.find(tag) is not None:
            stage[key] = bool(r.flag(task, tag))
    axes = {a: task.find(f"electricalCenter{a}") for a in "XYZ"}
    on = {a: (e is not None and (e.text or "").strip() == "true") for a, e in axes.items()}
    if on == {"X": True, "Y": False, "Z": True} or not any(on.values()):
        stage["electrical_center"] = on["X"]
        for e in axes.values():
            if e is not None:
                r.used.add(e)
    rotation = task.find("forcePlateRotation")
    if rotation is not None and (rotation.text or "").strip() == "false":
        r.used.add(rotation)
    for kind, term in r.cost_terms(task, GCP_COST_TERMS):
        enabled = r.flag(term, "is_enabled", False)
        error = r.number(term, "max_allowable_error", 0.0)
        stage[kind] = error if enabled else 0.0
    return stage


def _gcp(r: _Reader) -> list:
    tool, common = r.tool, {}
    base = r.text(tool, "input_directory", ".")
    if r.text(tool, "results_directory"):
        common["results_dir"] = r.text(tool, "results_directory")
    if r.text(tool, "input_model_file"):
        common["model"] = _path(r, r.text(tool, "input_model_file"))
    for tag, key in (("input_motion_file", "motion"), ("input_grf_file", "ground_reactions")):
        if r.text(tool, tag):
            common[key] = _path(r, r.text(tool, tag), base)
    for tag in ("kinematics_filter_cutoff", *GCP_INITIAL):
        if r.number(tool, tag) is not None:
            common[tag] = r.number(tool, tag)
    for tag in ("grid_width", "grid_height"):
        if r.number(tool, tag) is not None:
            common[tag] = r.integer(tool, tag)
    if r.flag(tool, "initialize_resting_spring_length") is not None:
        common["initialize_resting_spring_length"] = r.flag(tool,
                                                            "initialize_resting_spring_length")
    tasks = r.find(tool, "GCPTaskList")
    tasks = [] if tasks is None else sorted(
        list(tasks), key=lambda t: r.convert(t.findtext("index") or "0", t, "index"))
    deviations = []
    for i, task in enumerate(tasks[:3], 1):
        r.used.add(task)
        common[f"stage{i}"] = _gcp_stage(r, task)
        sd = task.find("neighborStandardDeviation")
        if sd is not None:
            deviations.append((r.convert(sd.text, task, "neighborStandardDeviation"), sd))
    for i in range(len(tasks) + 1, 4):
        common[f"stage{i}"] = {"enabled": False}
    if deviations:
        common["neighbor_standard_deviation"] = deviations[0][0]
        for value, e in deviations:
            if value == deviations[0][0]:
                r.used.add(e)
    r.notes.append("static_markers: nmsm places the grid from a static standing trial (.trc); "
                   "the reference settings name none: set it")
    surfaces = r.find(tool, "GCPContactSurfaceSet")
    out = []
    for surface in ([] if surfaces is None else list(surfaces)):
        r.used.add(surface)
        if r.flag(surface, "is_enabled", True) is False:
            r.use_all(surface, "disabled surface, not converted")
            continue
        s = dict(common)
        left = bool(r.flag(surface, "is_left_foot", False))
        s["is_left_foot"] = left
        for tag in ("start_time", "end_time", "belt_speed"):
            if r.number(surface, tag) is not None:
                s[tag] = r.number(surface, tag)
        for tag in GCP_SURFACE:
            if surface.find(tag) is not None:
                s[tag] = r.words(surface, tag)
        hindfoot = r.text(surface, "hindfoot_body")
        if hindfoot:
            s["hindfoot_body"] = hindfoot
            s["toes_body"] = hindfoot.replace("calcn", "toes")
            r.notes.append(f"toes_body = '{s['toes_body']}' (the reference finds the toes as "
                           f"the child of {hindfoot}): check it")
        for tag in GCP_MARKERS:
            if r.text(surface, tag):
                s[tag] = r.text(surface, tag)
        side = s.get("toe_marker", "R_")[:2]
        if side in ("R_", "L_"):
            s["midfoot_lateral_marker"] = f"{side}Midfoot_Lateral"
            s["static_medial_marker"] = f"{side}Toe_Joint_Medial"
            s["static_lateral_marker"] = f"{side}Toe_Joint_Lateral"
            r.notes.append("midfoot_lateral_marker and the static trial's toe-joint marker "
                           f"names follow the {side} prefix of toe_marker: check them")
        name = surface.get("name", f"surface{len(out) + 1}")
        out.append(Converted("gcp", s, suffix=name.lower().replace(" ", "_")))
    if not out:
        raise SettingsError(f"{r.path}: no enabled GCPContactSurface")
    if len(out) == 1:
        out[0].suffix = ""
    else:
        for c in out:
            c.settings["results_dir"] = f"{c.settings.get('results_dir', 'gcp')}_{c.suffix}"
    return out


# ---------------------------------------------------------------------- XML -> TOML
_CONVERTERS = {"jmp": _jmp, "mtp": _mtp, "ncp": _ncp, "gcp": _gcp}


def convert_settings(path) -> list:
    """The nmsm settings of the reference settings file ``path`` (.xml): a list of
    :class:`Converted` (one; one per enabled contact surface for GCP), each with the
    elements that were not converted. SettingsError naming the file when it is not one of
    the four tools' settings."""
    path = Path(path)
    root = read_xml(path, "NMSM Pipeline settings file", SettingsError)
    tools = [e for e in root if e.tag in TOOLS] if root.tag == "NMSMPipelineDocument" else []
    if len(tools) != 1:
        raise SettingsError(f"{path}: an NMSMPipelineDocument with one of "
                            f"{', '.join(TOOLS)} expected")
    tool = tools[0]
    reader = _Reader(path, tool)
    converted = _CONVERTERS[TOOLS[tool.tag]](reader)
    unmapped = reader.unmapped()
    empty = reader.empty()
    if empty:
        reader.notes.append(f"empty in the reference file (nothing to convert): "
                            f"{', '.join(empty)}")
    for c in converted:
        c.unmapped, c.notes = unmapped, list(dict.fromkeys(reader.notes))
    return converted


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (str, Path)):
        text = str(value).replace("\\", "\\\\").replace('"', '\\"')
        return f'"{text}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _key(key) -> str:
    key = str(key)
    return key if key.replace("_", "").replace("-", "").isalnum() else _toml_value(key)


def _toml_table(lines, name, table):
    """Plain keys first, then sub-tables ``[name.key]`` (arrays of tables for lists of
    dicts)."""
    plain = {k: v for k, v in table.items() if not isinstance(v, dict)
             and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))}
    if name and (plain or not table):
        lines.append(f"\n[{name}]")
    for k, v in plain.items():
        lines.append(f"{_key(k)} = {_toml_value(v)}")
    for k, v in table.items():
        if k in plain:
            continue
        sub = f"{name}.{_key(k)}" if name else _key(k)
        if isinstance(v, dict):
            if all(isinstance(x, dict) for x in v.values()) and v and name:
                for kk, vv in v.items():
                    _toml_table(lines, f"{sub}.{_key(kk)}", vv)
            else:
                _toml_table(lines, sub, v)
        else:
            for item in v:
                lines.append(f"\n[[{sub}]]")
                _toml_array_item(lines, sub, item)


def _toml_array_item(lines, name, item):
    nested = {}
    for k, v in item.items():
        if isinstance(v, dict) or (isinstance(v, list) and v and
                                   all(isinstance(x, dict) for x in v)):
            nested[k] = v
        else:
            lines.append(f"{_key(k)} = {_toml_value(v)}")
    for k, v in nested.items():
        sub = f"{name}.{_key(k)}"
        if isinstance(v, list):
            for x in v:
                lines.append(f"[[{sub}]]")
                _toml_array_item(lines, sub, x)
        else:
            for kk, vv in v.items():
                lines.append(f"[{sub}.{_key(kk)}]")
                for k3, v3 in vv.items():
                    lines.append(f"{_key(k3)} = {_toml_value(v3)}")


def _relative(value, folder: Path):
    if isinstance(value, Path):
        return Path(os.path.relpath(value, folder)).as_posix()
    if isinstance(value, dict):
        return {k: _relative(v, folder) for k, v in value.items()}
    if isinstance(value, list):
        return [_relative(v, folder) for v in value]
    return value


def toml_text(converted: Converted, source, folder) -> str:
    """The TOML file of ``converted`` (paths relative to ``folder``), its header naming the
    source, the elements not converted and the notes."""
    lines = [f"# nmsm {converted.phase} settings converted from {Path(source).name} by "
             "nmsm convert.", "# Paths are relative to this file. Keys not set here have "
             f"nmsm's defaults (nmsm template {converted.phase})."]
    if converted.unmapped:
        lines.append("# Elements of the reference file without a counterpart in nmsm "
                     "(not converted):")
        lines += [f"#   {u}" for u in converted.unmapped]
    else:
        lines.append("# Every element of the reference file was converted.")
    if converted.notes:
        lines.append("# Check:")
        lines += [f"#   {n}" for n in converted.notes]
    lines.append("")
    _toml_table(lines, "", _relative(converted.settings, Path(folder)))
    return "\n".join(lines) + "\n"


def write_converted(xml, out=None) -> list:
    """Convert the reference settings file ``xml`` and write the TOML file(s): ``out``
    (default ``<xml>.toml`` beside it; GCP with several surfaces: ``<out>_<surface>.toml``).
    Each file is checked by reading it with its phase's template before it is written.
    Returns ``[(path, Converted)]``."""
    from .cli import template
    from .settings import load_settings

    xml = Path(xml)
    target = Path(out) if out else xml.with_suffix(".toml")
    converted = convert_settings(xml)
    written = []
    for c in converted:
        path = target if not c.suffix else target.with_name(f"{target.stem}_{c.suffix}.toml")
        text = toml_text(c, xml, path.resolve().parent)
        with tempfile.TemporaryDirectory() as tmp:   # the file must load as nmsm settings
            check = Path(tmp) / path.name
            check.write_text(text)
            try:
                load_settings(check, template(c.phase))
            except SettingsError as exc:
                raise SettingsError(f"{xml}: the converted settings do not load: {exc}") from None
        with atomic_write(path) as fh:
            fh.write(text)
        written.append((path, c))
    return written


# -------------------------------------------------------------- results -> .osimx
def _model_of_mtp(folder: Path, meta: dict) -> str:
    import tomllib

    src = (meta.get("settings") or {}).get("settings_file")
    try:
        model = tomllib.loads(Path(src).read_text())["model_file"]
        p = Path(model)
        return str(p if p.is_absolute() else Path(src).parent / p)
    except (TypeError, KeyError, OSError, ValueError):
        return str(folder / meta.get("personalized_model", ""))


def osimx_from_results(folders, name=None) -> Osimx:
    """One :class:`~nmsm.reference_files.Osimx` of nmsm results folders: an MTP result
    gives the muscles (electromechanical delay, activation time constant, activation
    shape factor, EMG scale, optimal fibre length, tendon slack length, maximum isometric
    force), an NCP result the synergy groups (and counts), each GCP result one contact
    surface (its element stiffnesses and locations, the shared parameters, the foot's
    columns and markers). DataError naming the folder for another phase's result, or a GCP
    result whose elements have different resting lengths (``toes_offset``/``sole_tilt``:
    the .osimx has one resting length per surface)."""
    from . import results

    out = Osimx(name or "")
    for folder in map(Path, folders):
        meta = results.read_metadata(folder, ("mtp", "ncp", "gcp"), "MTP, NCP or GCP result")
        phase = meta["phase"]
        if phase == "mtp":
            p = meta["parameters"]
            for i, muscle in enumerate(meta["muscles"]):
                out.muscles[muscle] = {k: float(p[k][i]) for k in (
                    "electromechanical_delay", "activation_time_constant",
                    "activation_shape_factor", "emg_scale", "optimal_fiber_length",
                    "tendon_slack_length", "max_isometric_force")}
            model = _model_of_mtp(folder, meta)
        elif phase == "ncp":
            labels = meta["synergy_labels"]
            for group in meta["groups"]:
                out.synergies[group] = sum(1 for s in labels if s.rsplit("_", 1)[0] == group)
            model = (meta.get("settings") or {}).get("model", "")
        else:
            out.contact_surfaces.append(_surface(folder, meta))
            model = meta.get("model", "")
        if not out.associated_osim_model and model:
            out.associated_osim_model = os.path.normpath(str(model))
    if not out.name:
        out.name = Path(out.associated_osim_model).stem
    return out


def _surface(folder: Path, meta: dict) -> OsimxContactSurface:
    import numpy as np

    p, s = meta["parameters"], meta.get("settings", {})
    lengths = np.asarray(p.get("element_resting_lengths", [p["resting_length"]]), float)
    if np.ptp(lengths) > 1e-12:
        raise DataError("the elements' resting lengths differ (toes_offset or sole_tilt "
                        "calibrated); an .osimx surface has one resting_spring_length",
                        path=folder)
    values = {"is_left_foot": bool(s.get("is_left_foot", False)),
              "belt_speed": float(meta["belt_speed"])}
    for key in ("force_columns", "moment_columns", "electrical_center_columns"):
        values[key] = list(s[key])
    values["hindfoot_body"] = meta["grid"]["hindfoot_body"]
    for key in GCP_MARKERS:
        values[key] = s[key]
    values.update(resting_spring_length=float(lengths[0]),
                  dynamic_friction_coefficient=float(p["dynamic_friction"]),
                  viscous_friction_coefficient=float(p["viscous_friction"]),
                  damping_factor=float(p["dissipation"]),
                  latching_velocity=float(p["latch_velocity"]))
    springs = [OsimxSpring(e["name"], e["body"], np.asarray(e["location"], float),
                           float(e["stiffness"])) for e in meta["elements"]]
    return OsimxContactSurface(values, springs)


# --------------------------------------------------------------------------- CLI
def main(argv: list) -> int:
    """``nmsm convert SETTINGS.xml [-o OUT.toml]`` or ``nmsm convert FOLDER... -o
    OUT.osimx``."""
    from .reference_files import write_osimx

    parser = argparse.ArgumentParser(
        prog="nmsm convert", description="convert an NMSM Pipeline JMP/MTP/NCP/GCP settings "
        "file (.xml) into nmsm's TOML settings, naming every element without a counterpart; "
        "or nmsm MTP, NCP and GCP results folders into one .osimx the NMSM Pipeline reads")
    parser.add_argument("inputs", nargs="+", help="one settings .xml, or results folders")
    parser.add_argument("-o", "--output", help="the .toml (default: beside the .xml; - for "
                        "standard output) or .osimx file to write")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        if exc.code == 0:
            return 0
        raise NmsmError("usage: nmsm convert SETTINGS.xml [-o OUT.toml] | "
                        "nmsm convert FOLDER... -o OUT.osimx") from None
    first = Path(args.inputs[0])
    if first.suffix.lower() == ".xml":
        if len(args.inputs) != 1:
            raise NmsmError("nmsm convert: one settings .xml at a time")
        if args.output == "-":          # to stdout, paths relative to the .xml's folder
            for c in convert_settings(first):
                print(toml_text(c, first, first.resolve().parent))
            return 0
        for path, c in write_converted(first, args.output):
            print(f"wrote {path} (nmsm {c.phase}); {len(c.unmapped)} element(s) not "
                  "converted" + (":" if c.unmapped else ""))
            for u in c.unmapped:
                print(f"  {u}")
        return 0
    if not args.output or not args.output.lower().endswith(".osimx"):
        raise NmsmError("nmsm convert FOLDER...: give the .osimx to write with -o OUT.osimx")
    osimx = osimx_from_results(args.inputs)
    print(f"wrote {write_osimx(args.output, osimx)}: {len(osimx.muscles)} muscles, "
          f"{len(osimx.synergies)} synergy groups, {len(osimx.contact_surfaces)} contact "
          "surfaces")
    return 0
