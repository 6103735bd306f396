"""The challenge subject: the personalized sample subject with a modelled post-stroke
impairment of its paretic (right, muscle-driven) leg, and its versioned files.

``data/challenge/challenge.toml`` states the impairment with its sources; the arrays it
names (the paretic leg's muscles with their merged synergies, the merged synergies'
activations) are made by :func:`build_subject` from the whole-leg personalization of
:func:`nmsm.sarcoma.whole_leg_actuation`. :func:`subject_version` is a hash of every
subject file: a change of the subject changes it. Units: SI, radians.
"""
from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import DataError
from ..runtime import atomic_write

#: the healthy modules merged on the paretic leg (1-based, synergies ordered by the time of
#: their peak activation): early stance + late stance, swing + terminal swing (Clark 2010)
MERGED_PAIRS = ((1, 2), (3, 4))


def subject_folder() -> Path:
    """``data/challenge`` of the checkout."""
    from ..datasets import data_root

    return data_root() / "challenge"


def read_subject_settings(folder=None) -> dict:
    """``challenge.toml`` of ``folder`` (default :func:`subject_folder`), parsed."""
    path = Path(folder or subject_folder()) / "challenge.toml"
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError("the challenge subject file is missing", path=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"not a valid TOML file ({exc})", path=path) from None


def subject_files(folder=None) -> list:
    """The subject's files: ``challenge.toml`` and every file its ``[files]`` table names
    (DataError naming a missing one)."""
    folder = Path(folder or subject_folder())
    settings = read_subject_settings(folder)
    out = [folder / "challenge.toml"]
    for key, name in settings.get("files", {}).items():
        path = folder / str(name)
        if not path.is_file():
            raise DataError(f"files.{key}: '{name}' is missing", path=folder / "challenge.toml")
        out.append(path)
    return out


def subject_version(folder=None) -> str:
    """SHA-256 (first 16 hex digits) over the subject files' names and bytes, in order."""
    digest = hashlib.sha256()
    for path in subject_files(folder):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def merge_synergies(weights, activations, pairs=MERGED_PAIRS):
    """Merged synergy vectors (n_pairs, muscles; each the normalized sum of a pair's,
    summing to 1) and their activations (frames, n_pairs) refitted by non-negative least
    squares to the activations ``activations @ weights`` of the unmerged synergies; and the
    variance accounted for by the merged reconstruction."""
    from scipy.optimize import nnls

    from ..synergies import variance_accounted_for

    W = np.asarray(weights, float)
    C = np.asarray(activations, float)
    merged = np.array([W[i - 1] + W[j - 1] for i, j in pairs])
    merged /= merged.sum(axis=1, keepdims=True)
    target = C @ W
    refit = np.array([nnls(merged.T, row)[0] for row in target])
    return merged, refit, float(variance_accounted_for(target, refit @ merged))


@dataclass
class ChallengeSubject:
    """The loaded subject: ``settings`` (challenge.toml), the paretic ``muscles``
    (:class:`nmsm.ocp.MuscleActuation`, merged synergies, weakness applied), the merged
    synergies' ``synergy_activations`` (DataFrame on the cycle's time), the
    ``weakness`` {muscle: scale}, the ``version`` hash."""
    settings: dict
    muscles: object
    synergy_activations: pd.DataFrame
    weakness: dict
    version: str
    folder: Path


def load_subject(folder=None) -> ChallengeSubject:
    """The challenge subject of ``folder`` (default :func:`subject_folder`)."""
    from ..ocp import MuscleActuation

    folder = Path(folder or subject_folder())
    settings = read_subject_settings(folder)
    files = settings.get("files", {})
    for key in ("muscles", "synergy_activations"):
        if key not in files:
            raise DataError(f"missing key 'files.{key}'", path=folder / "challenge.toml")
    strength = settings.get("impairment", {}).get("strength", {})
    try:
        weakness = {str(m): float(strength["scale"]) for m in strength["muscles"]}
    except (KeyError, TypeError, ValueError):
        raise DataError("impairment.strength needs 'muscles' (names) and 'scale' (number)",
                        path=folder / "challenge.toml") from None
    muscles = MuscleActuation.load(folder / files["muscles"])
    table = pd.read_csv(folder / files["synergy_activations"], index_col="time")
    if table.shape[1] != muscles.n_synergies:
        raise DataError(f"{table.shape[1]} synergy activation columns for "
                        f"{muscles.n_synergies} synergies",
                        path=folder / files["synergy_activations"])
    return ChallengeSubject(settings, muscles.with_strength(weakness), table, weakness,
                            subject_version(folder), folder)


def build_subject(folder, n_samples=400, max_degree=4, mtp_iterations=25) -> dict:
    """Write the subject's arrays into ``folder`` (``challenge.toml`` must be there): the
    whole-leg personalization with 4 synergies (:func:`nmsm.sarcoma.whole_leg_actuation`),
    its synergies merged by :data:`MERGED_PAIRS` (:func:`merge_synergies`). Returns the
    facts to state (VAFs)."""
    from ..ocp import MuscleActuation
    from ..sarcoma import whole_leg_actuation

    folder = Path(folder)
    files = read_subject_settings(folder)["files"]
    control = whole_leg_actuation(n_synergies=4, n_samples=n_samples, max_degree=max_degree,
                                  mtp_iterations=mtp_iterations)
    m = control.muscles
    merged, refit, vaf = merge_synergies(m.synergy_weights,
                                         control.synergy_activations.to_numpy(float))
    MuscleActuation(list(m.coordinates), m.surrogate, m.parameters, merged,
                    m.pennation).save(folder / files["muscles"])
    table = pd.DataFrame(refit, index=control.synergy_activations.index,
                         columns=[f"synergy_{k + 1}" for k in range(len(merged))])
    with atomic_write(folder / files["synergy_activations"]) as fh:
        table.to_csv(fh, float_format="%.10g")
    return dict(healthy_vaf=float(control.info["nmf_vaf"]), merged_vaf=vaf,
                mtp_rmse=control.info["mtp_rmse"])
