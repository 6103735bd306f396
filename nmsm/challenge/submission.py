"""A Grand Challenge submission: one TOML file of numbers, read with a strict schema.

A submission is data, never code: it is parsed with :mod:`tomllib` and checked key by key
against :mod:`nmsm.challenge.rules`; nothing in it is executed or imported. A file is
rejected (:class:`SubmissionError`, every problem listed, each naming its key and the
limit) when it is larger than the file limit, is not UTF-8 TOML, has an unknown or a
missing key, a value of the wrong type or out of range, or names another challenge
version; :func:`read_submissions` also rejects every file of a team that submitted twice.
:data:`TEMPLATE` (``nmsm challenge template``) is a commented submission with every part
of the intervention space and its limits.
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import SettingsError
from .rules import CHALLENGE_VERSION, LIMITS, PARETIC_MUSCLES, Limits

_TEAM = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 _.-]*$")
_EMAIL = re.compile(r"^[^@\s]+@[^@\s]+\.[^@\s]+$")


class SubmissionError(SettingsError):
    """A rejected submission; ``problems`` lists every reason (key and limit named)."""

    def __init__(self, path, problems):
        self.path = None if path is None else str(path)
        self.problems = list(problems)
        where = f"{path}: " if path is not None else ""
        super().__init__(f"{where}submission rejected: " + "; ".join(self.problems))


@dataclass(frozen=True)
class Exoskeleton:
    """Ankle exoskeleton on the paretic side: torque (N m/kg, plantarflexion positive) at
    equally spaced nodes over the cycle, node 0 at the paretic heel strike, periodic
    (piecewise linear between nodes, the last node joins the first)."""
    torque_per_kg: tuple


@dataclass(frozen=True)
class FESChannel:
    """Added excitation ``amplitude`` (0-1) of one paretic muscle during ``windows``
    ((start, end) in % of the cycle)."""
    muscle: str
    amplitude: float
    windows: tuple


@dataclass(frozen=True)
class AFO:
    """Ankle-foot orthosis: a passive rotational spring at the paretic ankle,
    ``stiffness_per_kg`` (N m/rad/kg), ``neutral_angle`` (deg, dorsiflexion positive)."""
    stiffness_per_kg: float
    neutral_angle: float


@dataclass(frozen=True)
class Submission:
    """One parsed submission; ``strength_training``: {muscle: increase (fraction of the
    maximum isometric force)}. Parts left out are None / empty."""
    team: str
    contact: str
    challenge_version: int
    description: str = ""
    exoskeleton: Exoskeleton | None = None
    fes: tuple = ()
    strength_training: dict = field(default_factory=dict)
    afo: AFO | None = None
    path: str | None = None

    @property
    def team_key(self) -> str:
        """The team name compared for duplicates (case and spacing ignored)."""
        return " ".join(self.team.lower().split())

    def as_dict(self) -> dict:
        out = asdict(self)
        out.pop("path")
        return out


# ------------------------------------------------------------------ the checks, key by key
class _Checker:
    def __init__(self, limits: Limits):
        self.limits = limits
        self.problems = []

    def bad(self, key, message):
        self.problems.append(f"key '{key}' {message}")

    def keys(self, table, key, allowed, required):
        where = f"in '{key}' " if key else ""
        for k in table:
            if k not in allowed:
                self.problems.append(f"unknown key '{key + '.' if key else ''}{k}' {where}"
                                     f"(allowed: {', '.join(allowed)})")
        for k in required:
            if k not in table:
                self.problems.append(f"missing key '{key + '.' if key else ''}{k}'")

    def number(self, value, key, low, high, what, low_open=False):
        """A finite number in [low, high] (or (low, high]); None when it is not."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.bad(key, f"must be a number, got {type(value).__name__}")
            return None
        value = float(value)
        if not math.isfinite(value):
            self.bad(key, f"must be finite, got {value}")
            return None
        if value > high or value < low or (low_open and value == low):
            lower = f"> {low:g}" if low_open else f">= {low:g}"
            self.bad(key, f"= {value:g} is out of range: the limit is {lower} and "
                          f"<= {high:g} ({what})")
            return None
        return value

    def text(self, value, key, limit, pattern=None, what=""):
        if not isinstance(value, str):
            self.bad(key, f"must be a string, got {type(value).__name__}")
            return None
        if len(value) > limit:
            self.bad(key, f"is {len(value)} characters long: the limit is {limit}")
            return None
        if pattern is not None and not pattern.match(value):
            self.bad(key, f"= {value!r} is not {what}")
            return None
        return value

    def muscle(self, value, key):
        if not isinstance(value, str):
            self.bad(key, f"must be a muscle name (string), got {type(value).__name__}")
            return None
        if value not in PARETIC_MUSCLES:
            self.bad(key, f"= {value!r} is not a paretic muscle (one of: "
                          f"{', '.join(PARETIC_MUSCLES)})")
            return None
        return value

    def table(self, value, key, fields):
        """``value`` if it is a table (its keys checked: exactly ``fields``), else None."""
        if not isinstance(value, dict):
            self.bad(key, f"must be a table ([{key}])")
            return None
        self.keys(value, key, fields, fields)
        return value

    def tables(self, value, key, limit, what):
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.bad(key, f"must be an array of tables ([[{key}]] entries)")
            return []
        if len(value) > limit:
            self.bad(key, f"has {len(value)} entries: the limit is {limit} ({what})")
            return []
        return value


def _exoskeleton(c: _Checker, table):
    L = c.limits
    if c.table(table, "exoskeleton", ("torque_per_kg",)) is None:
        return None
    nodes = table.get("torque_per_kg")
    if nodes is None:
        return None
    if not isinstance(nodes, list):
        c.bad("exoskeleton.torque_per_kg", "must be an array of numbers")
        return None
    if not L.exo_min_nodes <= len(nodes) <= L.exo_max_nodes:
        c.bad("exoskeleton.torque_per_kg", f"has {len(nodes)} nodes: the limit is "
                                           f"{L.exo_min_nodes} to {L.exo_max_nodes} nodes")
        return None
    values = [c.number(v, f"exoskeleton.torque_per_kg[{k}]", -L.exo_peak_torque,
                       L.exo_peak_torque, "peak exoskeleton torque, N m/kg")
              for k, v in enumerate(nodes)]
    return None if None in values else Exoskeleton(tuple(values))


def _windows(c: _Checker, value, key):
    L = c.limits
    if not isinstance(value, list) or not value:
        c.bad(key, "must be a non-empty array of [start, end] pairs (% of the cycle)")
        return None
    if len(value) > L.fes_max_windows:
        c.bad(key, f"has {len(value)} windows: the limit is {L.fes_max_windows} per muscle")
        return None
    out = []
    for k, w in enumerate(value):
        wk = f"{key}[{k}]"
        if not isinstance(w, list) or len(w) != 2:
            c.bad(wk, "must be a [start, end] pair (% of the cycle)")
            return None
        start = c.number(w[0], f"{wk}[0]", 0.0, 100.0, "window start, % of the cycle")
        end = c.number(w[1], f"{wk}[1]", 0.0, 100.0, "window end, % of the cycle")
        if start is None or end is None:
            return None
        if end - start < L.fes_min_window:
            c.bad(wk, f"= [{start:g}, {end:g}] is shorter than the limit of "
                      f"{L.fes_min_window:g} % of the cycle (end must exceed start by it)")
            return None
        out.append((start, end))
    out.sort()
    for (s0, e0), (s1, e1) in zip(out, out[1:]):
        if s1 < e0:
            c.bad(key, f"windows [{s0:g}, {e0:g}] and [{s1:g}, {e1:g}] overlap")
            return None
    return tuple(out)


def _fes(c: _Checker, value):
    L = c.limits
    out, seen = [], set()
    for k, entry in enumerate(c.tables(value, "fes", L.fes_max_muscles, "FES muscles")):
        key = f"fes[{k}]"
        c.keys(entry, key, ("muscle", "amplitude", "windows"),
               ("muscle", "amplitude", "windows"))
        muscle = c.muscle(entry.get("muscle"), f"{key}.muscle") if "muscle" in entry else None
        if muscle is not None and muscle in seen:
            c.bad(f"{key}.muscle", f"= {muscle!r} is stimulated twice (one entry per muscle)")
            muscle = None
        seen.add(muscle)
        amplitude = c.number(entry["amplitude"], f"{key}.amplitude", 0.0, L.fes_max_amplitude,
                             "FES amplitude cap, added excitation", low_open=True) \
            if "amplitude" in entry else None
        windows = _windows(c, entry["windows"], f"{key}.windows") if "windows" in entry \
            else None
        if None not in (muscle, amplitude, windows):
            out.append(FESChannel(muscle, amplitude, windows))
    return tuple(out)


def _strength(c: _Checker, value):
    L = c.limits
    out = {}
    for k, entry in enumerate(c.tables(value, "strength_training", L.strength_max_muscles,
                                       "strength-trained muscles")):
        key = f"strength_training[{k}]"
        c.keys(entry, key, ("muscle", "increase"), ("muscle", "increase"))
        muscle = c.muscle(entry.get("muscle"), f"{key}.muscle") if "muscle" in entry else None
        if muscle is not None and muscle in out:
            c.bad(f"{key}.muscle", f"= {muscle!r} is trained twice (one entry per muscle)")
            muscle = None
        increase = c.number(entry["increase"], f"{key}.increase", 0.0,
                            L.strength_max_increase,
                            "strength increase, fraction of the maximum isometric force",
                            low_open=True) if "increase" in entry else None
        if muscle is not None and increase is not None:
            out[muscle] = increase
    return out


def _afo(c: _Checker, table):
    L = c.limits
    if c.table(table, "afo", ("stiffness_per_kg", "neutral_angle")) is None:
        return None
    k = c.number(table["stiffness_per_kg"], "afo.stiffness_per_kg", 0.0, L.afo_max_stiffness,
                 "AFO rotational stiffness, N m/rad/kg", low_open=True) \
        if "stiffness_per_kg" in table else None
    lo, hi = L.afo_neutral_angle
    a = c.number(table["neutral_angle"], "afo.neutral_angle", lo, hi,
                 "AFO neutral angle, deg, dorsiflexion positive") \
        if "neutral_angle" in table else None
    return None if k is None or a is None else AFO(k, a)


TOP_KEYS = ("challenge_version", "team", "contact", "description", "exoskeleton", "fes",
            "strength_training", "afo")


def parse_submission(text: str, path=None, limits: Limits = LIMITS) -> Submission:
    """The :class:`Submission` in TOML ``text`` (``path`` only names it in messages);
    :class:`SubmissionError` listing every problem."""
    if len(text.encode()) > limits.max_file_bytes:
        raise SubmissionError(path, [f"the file is {len(text.encode())} bytes: the limit is "
                                     f"{limits.max_file_bytes} bytes"])
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SubmissionError(path, [f"not valid TOML ({exc})"]) from None
    c = _Checker(limits)
    c.keys(data, "", TOP_KEYS, ("challenge_version", "team", "contact"))
    version = data.get("challenge_version")
    if "challenge_version" in data and (isinstance(version, bool) or version !=
                                        CHALLENGE_VERSION):
        c.bad("challenge_version", f"= {version!r} is not this challenge's version: the "
                                   f"submission must say challenge_version = "
                                   f"{CHALLENGE_VERSION}")
    team = c.text(data["team"], "team", limits.max_team, _TEAM,
                  "a team name (letters, digits, spaces, '_', '.', '-', starting with a "
                  "letter or digit)") if "team" in data else None
    contact = c.text(data["contact"], "contact", limits.max_text, _EMAIL,
                     "an e-mail address") if "contact" in data else None
    description = c.text(data.get("description", ""), "description", limits.max_text)
    exo = _exoskeleton(c, data["exoskeleton"]) if "exoskeleton" in data else None
    fes = _fes(c, data["fes"]) if "fes" in data else ()
    strength = _strength(c, data["strength_training"]) if "strength_training" in data else {}
    afo = _afo(c, data["afo"]) if "afo" in data else None
    if c.problems:
        raise SubmissionError(path, c.problems)
    return Submission(team, contact, int(version), description, exo, fes, strength, afo,
                      None if path is None else str(path))


def read_submission(path, limits: Limits = LIMITS) -> Submission:
    """Parse the submission file ``path`` (the size is checked before it is read)."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise SubmissionError(path, [f"cannot be read ({exc.strerror})"]) from None
    if size > limits.max_file_bytes:
        raise SubmissionError(path, [f"the file is {size} bytes: the limit is "
                                     f"{limits.max_file_bytes} bytes"])
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SubmissionError(path, [f"is not UTF-8 text ({exc.reason} at byte "
                                     f"{exc.start})"]) from None
    return parse_submission(text, path, limits)


def read_submissions(folder, limits: Limits = LIMITS):
    """Every ``*.toml`` in ``folder`` (sorted by name): ``(accepted, rejected)``, dicts
    keyed by file stem of :class:`Submission` and of the rejection message. Every file of
    a team name that appears more than once is rejected."""
    accepted, rejected = {}, {}
    for path in sorted(Path(folder).glob("*.toml")):
        try:
            accepted[path.stem] = read_submission(path, limits)
        except SubmissionError as exc:
            rejected[path.stem] = str(exc)
    teams = {}
    for stem, sub in accepted.items():
        teams.setdefault(sub.team_key, []).append(stem)
    for key, stems in teams.items():
        if len(stems) > 1:
            files = ", ".join(f"{s}.toml" for s in stems)
            for s in stems:
                sub = accepted.pop(s)
                rejected[s] = str(SubmissionError(sub.path, [
                    f"key 'team' = {sub.team!r} is a duplicate team name: one submission "
                    f"per team, found in {files}"]))
    return accepted, dict(sorted(rejected.items()))


def _template(limits: Limits) -> str:
    L = limits
    lo, hi = L.afo_neutral_angle
    return f"""\
# Grand Challenge submission: design an intervention that makes the virtual post-stroke
# subject's walking more symmetric. Numbers only: the scorer reads this file as data and
# rejects it when a key is unknown or a value is outside the limits stated here.
# Lines starting with '#' are comments; remove the '#' in front of a part to use it.
# Every part of the intervention is optional; with none, the entry is the baseline.
# Times are in % of the gait cycle, 0 % = paretic heel strike.
# File: at most {L.max_file_bytes} bytes. Check it with `nmsm challenge check THIS_FILE`.

# the version of the subject and rules: must be {CHALLENGE_VERSION}
challenge_version = {CHALLENGE_VERSION}
# 1-{L.max_team} characters: letters, digits, spaces, _ . - ; one entry per team
team = "my team"
contact = "me@example.org"   # an e-mail address
description = ""             # optional, at most {L.max_text} characters

# Ankle exoskeleton on the paretic side: torque in N m per kg of body mass,
# plantarflexion positive, at {L.exo_min_nodes}-{L.exo_max_nodes} nodes equally spaced over the
# cycle (node 0 at 0 %), piecewise linear and periodic.
# Limits: |torque| <= {L.exo_peak_torque:g} N m/kg at every node; mean positive mechanical
# power over the predicted cycle <= {L.exo_positive_power:g} W/kg (checked on the predicted
# gait: over the budget scores nothing).
#[exoskeleton]
#torque_per_kg = [0.0, 0.0, 0.0, 0.05, 0.15, 0.25, 0.1, 0.0, 0.0, 0.0]

# Functional electrical stimulation of up to {L.fes_max_muscles} paretic muscles, one [[fes]]
# entry each: added excitation 0 < amplitude <= {L.fes_max_amplitude:g} (excitations stay
# within 0-1) during 1-{L.fes_max_windows} windows [start, end] in % of the cycle,
# 0 <= start, end <= 100, each at least {L.fes_min_window:g} % long, not overlapping.
# Muscle names: the paretic (right) leg's muscles of the model (soleus_r, gasmed_r,
# tibant_r, ...).
#[[fes]]
#muscle = "tibant_r"
#amplitude = 0.2
#windows = [[60.0, 95.0]]

# Targeted strength training of up to {L.strength_max_muscles} paretic muscles, one
# [[strength_training]] entry each: 0 < increase <= {L.strength_max_increase:g} of the
# muscle's maximum isometric force (0.2 = +20 %).
#[[strength_training]]
#muscle = "soleus_r"
#increase = 0.2

# Ankle-foot orthosis on the paretic side: a passive rotational spring,
# 0 < stiffness_per_kg <= {L.afo_max_stiffness:g} N m/rad per kg, neutral_angle {lo:g} to {hi:g} deg
# (dorsiflexion positive; the spring's torque is zero there).
#[afo]
#stiffness_per_kg = 1.0
#neutral_angle = 0.0
"""


#: the commented submission template (``nmsm challenge template``)
TEMPLATE = _template(LIMITS)
