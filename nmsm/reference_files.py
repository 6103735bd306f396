"""Readers of the NMSM Pipeline's own files (the reference pipeline), one reader each,
and the writer of its ``.osimx`` personalization files.

- :func:`read_osimx` / :func:`write_osimx`: the one ``.osimx`` reader and its writer, an
  :class:`Osimx` in SI units (muscles of MTP/NCP, synergy groups of NCP, contact surfaces of
  GCP), with the reference's element names, order and comments;
- :func:`read_osimx_parameters`: calibrated Hill parameters of an ``.osimx`` file
  (``RCNLMuscle`` entries: ``optimal_fiber_length`` m, ``tendon_slack_length`` m,
  ``max_isometric_force`` N);
- :func:`read_muscle_analysis`: an OpenSim MuscleAnalysis folder as the pipeline lays it out
  (``<trial>_Length.sto``, ``<trial>_Velocity.sto``, ``<trial>_MomentArm_<coordinate>.sto``;
  m, m/s, m), optionally on the frames of another file;
- :func:`read_reference_settings`: the problem a ``MuscleTendonPersonalizationTool`` settings
  file (.xml) describes;
- :func:`read_reference_results`: a ``MTPResults*`` folder of the pipeline's MTP.

Errors are :class:`~nmsm.errors.DataError` (or SettingsError for settings files) naming the
file, the muscle or the column. These functions read or write; they compute nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import DataError, SettingsError
from .io import on_frames, read_table, read_xml
from .muscle import MuscleParameters
from .runtime import atomic_write

#: the Hill parameters an .osimx file calibrates (m, m, N)
OSIMX_PARAMETERS = ("optimal_fiber_length", "tendon_slack_length", "max_isometric_force")

# ------------------------------------------------------------------------------ .osimx
#: RCNLMuscle elements: (tag, key in Osimx.muscles, SI units per file unit, comment); the
#: reference stores delays in 0.1 s and activation time constants in 0.01 s
MUSCLE_FIELDS = (
    ("electromechanical_delay", "electromechanical_delay", 0.1,
     "Optimized electromechanical delay"),
    ("activation_time_constant", "activation_time_constant", 0.01,
     "Optimized activation time constant"),
    ("activation_nonlinearity_constant", "activation_shape_factor", 1.0,
     "Optimized activation nonlinearity constant"),
    ("emg_scale_factor", "emg_scale", 1.0, "Optimized EMG scale factor"),
    ("optimal_fiber_length", "optimal_fiber_length", 1.0, "Optimized optimal fiber length"),
    ("tendon_slack_length", "tendon_slack_length", 1.0, "Optimized tendon slack length"),
    ("max_isometric_force", "max_isometric_force", 1.0, "Optimized max isometric force"),
)
#: keys of :attr:`Osimx.muscles` entries (s, s, -, -, m, m, N)
MUSCLE_KEYS = tuple(f[1] for f in MUSCLE_FIELDS)

#: RCNLContactSurface elements: (tag, kind, comment written before it or None)
CONTACT_FIELDS = (
    ("is_left_foot", "bool", "Flag indicating whether foot model should be mirrored"),
    ("belt_speed", "float", "Speed of treadmill belt for recorded motion. Set to 0 if not "
                            "applicable"),
    ("force_columns", "words", "Names of the force columns in the grf file, ordered X, Y, Z"),
    ("moment_columns", "words", "Names of the moment columns in the grf file, ordered X, Y, Z"),
    ("electrical_center_columns", "words",
     "Names of the electrical center columns in the grf file, ordered X, Y, Z"),
    ("hindfoot_body", "str", "Name of the hindfoot body in the model file"),
    ("toe_marker", "str", "Names of the markers used to define the foot area"),
    ("medial_marker", "str", None),
    ("lateral_marker", "str", None),
    ("heel_marker", "str", None),
    ("midfoot_superior_marker", "str", None),
    ("resting_spring_length", "float", "The resting spring length of the surface"),
    ("dynamic_friction_coefficient", "float",
     "The dynamic friction coefficient of the surface"),
    ("viscous_friction_coefficient", "float",
     "The viscous friction coefficient of the surface"),
    ("damping_factor", "float", "The damping factor of the surface"),
    ("latching_velocity", "float", "The latching velocity of the surface"),
)
SPRING_COMMENTS = {"parent_body": "The body that the spring is attached to",
                   "location": "The location of the spring in the body it is attached to",
                   "spring_constant": "The modeled spring constant for the spring"}


@dataclass
class OsimxSpring:
    """One contact element of a GCP surface: body, location in it (m), stiffness (N/m)."""
    name: str
    parent_body: str
    location: np.ndarray
    spring_constant: float


@dataclass
class OsimxContactSurface:
    """One foot's GCP personalization (SI units: m, m/s, s/m, N/m); ``values``: the
    :data:`CONTACT_FIELDS` by tag (bool, float, str or list of str)."""
    values: dict
    springs: list = field(default_factory=list)


@dataclass
class Osimx:
    """An NMSM Pipeline ``.osimx`` file in SI units.

    ``muscles``: name -> {key of :data:`MUSCLE_KEYS`: value} (MTP, NCP); ``synergies``:
    muscle group -> number of synergies (NCP); ``contact_surfaces``: GCP feet;
    ``unread``: elements of a file this reader does not know (their paths), never silently
    dropped."""
    name: str
    associated_osim_model: str = ""
    muscles: dict = field(default_factory=dict)
    synergies: dict = field(default_factory=dict)
    contact_surfaces: list = field(default_factory=list)
    unread: list = field(default_factory=list)


def _number(text, path, where):
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise DataError(f"{where}: '{text}' is not a number", path=path) from None
    if not np.isfinite(value):
        raise DataError(f"{where}: '{text.strip()}' is not a finite number", path=path)
    return value


def _count(text, path, where, error=DataError):
    """A whole number >= 1 (synergy counts)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = float("nan")
    if not (np.isfinite(value) and value == int(value) and value >= 1):
        message = f"{where}: '{(text or '').strip()}' is not a whole number (1 or more)"
        if error is DataError:
            raise DataError(message, path=path)
        raise error(f"{path}: {message}")
    return int(value)


def _contact_value(kind, text, path, where):
    text = (text or "").strip()
    if kind == "bool":
        if text not in ("true", "false"):
            raise DataError(f"{where}: '{text}' is not true or false", path=path)
        return text == "true"
    if kind == "float":
        return _number(text, path, where)
    return text.split() if kind == "words" else text


def read_osimx(path) -> Osimx:
    """The ``.osimx`` file ``path`` (written by the NMSM Pipeline or by :func:`write_osimx`).

    DataError naming the file and element when the file is unreadable, is not an
    ``NMSMPipelineDocument`` with an ``OsimxModel``, or a value is not a number (or
    true/false) where one is expected."""
    path = Path(path)
    root = read_xml(path, ".osimx file")
    model = root.find("OsimxModel") if root.tag == "NMSMPipelineDocument" else None
    if model is None:
        raise DataError("not an .osimx file (NMSMPipelineDocument/OsimxModel expected)",
                        path=path)
    out = Osimx(model.get("name", ""),
                (model.findtext("associated_osim_model") or "").strip())
    fields = {f[0]: f for f in MUSCLE_FIELDS}
    contact = {f[0]: f for f in CONTACT_FIELDS}
    for child in model:
        if child.tag == "associated_osim_model":
            continue
        if child.tag == "RCNLMuscleSet":
            for m in child:
                name = m.get("name")
                if m.tag != "RCNLMuscle" or not name:
                    out.unread.append(f"RCNLMuscleSet/{m.tag}")
                    continue
                entry = out.muscles.setdefault(name, {})
                for e in m:
                    if e.tag not in fields:
                        out.unread.append(f"RCNLMuscle[{name}]/{e.tag}")
                        continue
                    if e.text is None or not e.text.strip():
                        continue
                    _, key, unit, _ = fields[e.tag]
                    entry[key] = _number(e.text, path, f"muscle '{name}': {e.tag}") * unit
        elif child.tag == "RCNLSynergySet":
            for syn in child:
                group = (syn.findtext("muscle_group_name") or "").strip()
                count = syn.findtext("num_synergies")
                if syn.tag != "RCNLSynergy" or not group or count is None:
                    out.unread.append(f"RCNLSynergySet/{syn.tag}")
                    continue
                out.synergies[group] = _count(count, path, f"synergy group '{group}'")
        elif child.tag == "RCNLContactSurfaceSet":
            for k, surface in enumerate(child):
                where = f"RCNLContactSurface {k + 1}"
                values, springs = {}, []
                for e in surface:
                    if e.tag == "GCPSpringSet":
                        for sp in e:
                            name = sp.get("name", "")
                            loc = (sp.findtext("location") or "").split()
                            if len(loc) != 3:
                                raise DataError(f"{where}: spring '{name}': location needs "
                                                "3 numbers", path=path)
                            springs.append(OsimxSpring(
                                name, (sp.findtext("parent_body") or "").strip(),
                                np.array([_number(v, path, f"{where}: spring '{name}'")
                                          for v in loc]),
                                _number(sp.findtext("spring_constant"), path,
                                        f"{where}: spring '{name}': spring_constant")))
                    elif e.tag in contact:
                        values[e.tag] = _contact_value(contact[e.tag][1], e.text, path,
                                                       f"{where}: {e.tag}")
                    else:
                        out.unread.append(f"{where}/{e.tag}")
                out.contact_surfaces.append(OsimxContactSurface(values, springs))
        else:
            out.unread.append(child.tag)
    return out


def _text(value) -> str:
    """A value as the reference writes it: true/false, words separated by spaces, numbers
    with 15 significant digits (integers without a decimal point)."""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple, np.ndarray)):
        return " ".join(_text(v) for v in value)
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{v} cannot be written to an .osimx file")
    return f"{v:.15g}"


def osimx_text(osimx: Osimx) -> str:
    """The XML text of ``osimx``, laid out as the NMSM Pipeline writes its files (element
    names, order, comments, three-space indentation)."""
    from xml.sax.saxutils import escape, quoteattr

    lines = ['<?xml version="1.0" encoding="utf-8"?>',
             '<NMSMPipelineDocument Version="0.1.0">',
             f'   <OsimxModel name={quoteattr(osimx.name)}>',
             '      <!--File name of associated .osim file-->',
             f'      <associated_osim_model>{escape(osimx.associated_osim_model)}'
             '</associated_osim_model>']

    def element(indent, tag, value, comment=None):
        pad = " " * indent
        if comment:
            lines.append(f"{pad}<!--{comment}-->")
        lines.append(f"{pad}<{tag}>{escape(_text(value))}</{tag}>")

    if osimx.muscles:
        lines.append("      <RCNLMuscleSet>")
        for name, values in osimx.muscles.items():
            lines.append(f"         <RCNLMuscle name={quoteattr(name)}>")
            for tag, key, unit, comment in MUSCLE_FIELDS:
                if key in values:
                    element(12, tag, float(values[key]) / unit, comment)
            lines.append("         </RCNLMuscle>")
        lines.append("      </RCNLMuscleSet>")
    if osimx.synergies:
        lines += ["      <!--The set of synergies from NCP to find the values in this osimx "
                  "file-->", "      <RCNLSynergySet>"]
        for group, count in osimx.synergies.items():
            lines += ["         <RCNLSynergy>",
                      "            <!--The name of the muscle group associated with this "
                      "synergy-->",
                      f"            <muscle_group_name>{escape(group)}</muscle_group_name>",
                      "            <!--The number of synergies used by this synergy group-->",
                      f"            <num_synergies>{int(count)}</num_synergies>",
                      "         </RCNLSynergy>"]
        lines.append("      </RCNLSynergySet>")
    if osimx.contact_surfaces:
        lines.append("      <RCNLContactSurfaceSet>")
        for surface in osimx.contact_surfaces:
            lines.append("         <RCNLContactSurface>")
            for tag, _, comment in CONTACT_FIELDS:
                if tag in surface.values:
                    element(12, tag, surface.values[tag], comment)
            lines += ["            <!--The set of springs for the contact surface-->",
                      "            <GCPSpringSet>"]
            for sp in surface.springs:
                lines.append(f"               <GCPSpring name={quoteattr(sp.name)}>")
                element(18, "parent_body", sp.parent_body, SPRING_COMMENTS["parent_body"])
                element(18, "location", np.asarray(sp.location, float),
                        SPRING_COMMENTS["location"])
                element(18, "spring_constant", sp.spring_constant,
                        SPRING_COMMENTS["spring_constant"])
                lines.append("               </GCPSpring>")
            lines += ["            </GCPSpringSet>", "         </RCNLContactSurface>"]
        lines.append("      </RCNLContactSurfaceSet>")
    lines += ["   </OsimxModel>", "</NMSMPipelineDocument>"]
    return "\n".join(lines)


def write_osimx(path, osimx: Osimx) -> Path:
    """Write ``osimx`` to ``path`` (atomically) in the NMSM Pipeline's layout; returns the
    path. ValueError when ``osimx`` has elements it cannot write (``unread``)."""
    if osimx.unread:
        raise ValueError(f"{path}: elements of unknown meaning cannot be written: "
                         f"{', '.join(osimx.unread)}")
    path = Path(path)
    with atomic_write(path) as fh:
        fh.write(osimx_text(osimx))
    return path



def read_osimx_parameters(path, parameters: MuscleParameters) -> MuscleParameters:
    """``parameters`` with the values calibrated by the reference pipeline's muscle-tendon
    personalization, read from its ``.osimx`` file (``RCNLMuscle`` entries with
    ``optimal_fiber_length``, ``tendon_slack_length``, ``max_isometric_force``; m, m, N);
    muscles or values missing from the file keep those of ``parameters``.

    DataError naming the file when it is unreadable, a value is not a number, or the file
    has none of the muscles of ``parameters``.
    """
    osimx = read_osimx(path)
    values = {k: np.array(getattr(parameters, k), float) for k in OSIMX_PARAMETERS}
    index = {n: i for i, n in enumerate(parameters.names)}
    found = [n for n in osimx.muscles if n in index]
    if not found:
        raise DataError("no RCNLMuscle of the model's muscles found", path=path)
    for name in found:
        for key in values:
            if key in osimx.muscles[name]:
                values[key][index[name]] = osimx.muscles[name][key]
    return replace(parameters, names=list(parameters.names), **values)


def muscle_analysis_muscles(folder, trial) -> list:
    """The muscles (columns) of ``<folder>/<trial>_Length.sto``."""
    return list(read_table(Path(folder) / f"{trial}_Length.sto").columns)


def read_muscle_analysis(folder, trial, coordinate_names, muscle_names=None, time=None,
                         velocities=True):
    """Geometry written by OpenSim's MuscleAnalysis for ``trial`` (the file prefix) in
    ``folder``: ``<trial>_Length.sto``, ``<trial>_Velocity.sto`` and
    ``<trial>_MomentArm_<coordinate>.sto``.

    ``muscle_names``: default, every muscle of the Length file. ``time`` (s): frames to
    return, each file interpolated linearly onto them (:func:`nmsm.io.on_frames`); default,
    the Length file's frames, and every other file must have the same time column.
    ``velocities=False``: the Velocity file is not read (None is returned for it).

    Returns (time (frames,), muscle names, lengths (frames, muscles) m, velocities
    (frames, muscles) m/s or None, moment arms (frames, muscles, coordinates) m).
    """
    folder = Path(folder)
    length_path = folder / f"{trial}_Length.sto"
    lengths = read_table(length_path)
    names = list(lengths.columns) if muscle_names is None else list(muscle_names)
    labels = (["Velocity"] if velocities else []) + [f"MomentArm_{c}" for c in coordinate_names]
    paths = [folder / f"{trial}_{label}.sto" for label in labels]
    tables = [read_table(p) for p in paths]
    if time is None:
        time = lengths.index.to_numpy()
        for table, path in zip(tables, paths):
            if len(table) != len(lengths) or not np.allclose(table.index, lengths.index):
                raise DataError("time column differs from the Length file", path=path)
    else:
        time = np.asarray(time, float)
        lengths = on_frames(lengths, time, length_path)
        tables = [on_frames(t, time, p) for t, p in zip(tables, paths)]
    for table, path in zip([lengths, *tables], [length_path, *paths]):
        absent = [m for m in names if m not in table.columns]
        if absent:
            raise DataError(f"no column for muscle(s) {absent}", path=path)
    if velocities:
        speeds, tables = tables[0][names].to_numpy(float), tables[1:]
    else:
        speeds = None
    arms = np.stack([t[names].to_numpy(float) for t in tables], axis=2)
    return time, names, lengths[names].to_numpy(float), speeds, arms


def read_reference_settings(path) -> dict:
    """The parts of an NMSM Pipeline ``MuscleTendonPersonalizationTool`` settings file
    (.xml) that define the problem: coordinates, EMG channel groups, groups without EMG,
    activation and fibre-length groups, synergy extrapolation (enabled, count)."""
    path = Path(path)
    root = read_xml(path, "MTP settings file", SettingsError)
    tool = root.find("MuscleTendonPersonalizationTool")
    if tool is None:
        raise SettingsError(f"{path}: no MuscleTendonPersonalizationTool element")

    def words(tag):
        return (tool.findtext(tag) or "").split()

    synergy = tool.find("MTPSynergyExtrapolation")
    enabled = synergy is not None and (synergy.findtext("is_enabled") or "").strip() == "true"
    return {
        "coordinates": words("coordinate_list"),
        "emg_channels": words("collected_emg_channel_muscle_groups"),
        "missing_emg_groups": words("missing_emg_channel_muscle_groups"),
        "activation_groups": words("activation_muscle_groups"),
        "fiber_length_groups": words("normalized_fiber_length_muscle_groups"),
        "synergy_extrapolation": enabled,
        "n_synergies": (_count(synergy.findtext("number_of_synergies") or "3", path,
                               "MTPSynergyExtrapolation/number_of_synergies", SettingsError)
                        if synergy is not None else 0),
        "results_dir": (tool.findtext("results_directory") or "").strip(),
    }


def read_reference_results(folder) -> dict:
    """Results of the reference pipeline's MTP (a ``MTPResults*`` folder): parameters in
    SI units (from its ``.osimx`` and ``muscleModelParameters.sto``), and DataFrames of its
    model moments (with synergy extrapolation when present), inverse-dynamics moments,
    activations and normalized fibre lengths. For side-by-side comparison only."""
    folder = Path(folder)
    osimx = sorted(folder.glob("*.osimx"))
    if not osimx:
        raise DataError("no .osimx file (reference MTP results expected)", path=folder)
    model = read_osimx(osimx[0])
    names = list(model.muscles)
    values = {key: np.array([model.muscles[n].get(key, np.nan) for n in names], float)
              for key in MUSCLE_KEYS}
    analysis = folder / "Analysis"

    def table(kind):
        path = analysis / kind / f"gait_1_{kind}.sto"
        return read_table(path) if path.is_file() else None

    moments = table("modelJointMomentsSynx")
    if moments is None:
        moments = table("modelJointMoments")
    activations = table("muscleActivationsSynx")
    if activations is None:
        activations = table("muscleActivations")
    return {"muscles": names, "parameters": values,
            "model_moments": moments,
            "inverse_dynamics_moments": table("inverseDynamicsJointMoments"),
            "activations": activations,
            "normalized_fiber_lengths": table("normalizedFiberLengths")}
