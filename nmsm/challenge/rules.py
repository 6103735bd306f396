"""The rules of the Grand Challenge, version by version: the subject's paretic side and
muscles, the hard limits of every part of the intervention space, the file limits.

A change of the challenge subject, a limit or the score formula is a new challenge version
(:data:`CHALLENGE_VERSION`); a submission names the version it was made for.
Units: torques N m per kg of body mass, power W/kg, stiffness N m/rad per kg, angles deg,
times in % of the gait cycle (0 % = paretic heel strike).
"""
from __future__ import annotations

from dataclasses import dataclass

#: the version of the challenge (subject, rules, score formula) this kit implements
CHALLENGE_VERSION = 1

#: the challenge subject (:func:`nmsm.challenge.subject.subject_version`, a hash of its
#: files) each version was made with: a changed subject needs a new version
SUBJECT_VERSIONS = {1: "0e20ebacf51c8e41"}

#: the paretic side: the side of the sample model that has muscles
PARETIC_SIDE = "r"

#: the paretic leg's muscles (UF_Subject_3_Scaled.osim, right leg), the only names an
#: FES channel or a strength-training entry may use
PARETIC_MUSCLES = (
    "addbrev_r", "addlong_r", "addmagDist_r", "addmagIsch_r", "addmagMid_r", "addmagProx_r",
    "bflh_r", "bfsh_r", "edl_r", "ehl_r", "fdl_r", "fhl_r", "gaslat_r", "gasmed_r", "gem_r",
    "glmax1_r", "glmax2_r", "glmax3_r", "glmed1_r", "glmed2_r", "glmed3_r", "glmin1_r",
    "glmin2_r", "glmin3_r", "grac_r", "iliacus_r", "pect_r", "perbrev_r", "perlong_r",
    "piri_r", "psoas_r", "quadfem_r", "recfem_r", "sart_r", "semimem_r", "semiten_r",
    "soleus_r", "tfl_r", "tibant_r", "tibpost_r", "vasint_r", "vaslat_r", "vasmed_r")


@dataclass(frozen=True)
class Limits:
    """Hard limits of the intervention space (units in the module docstring)."""
    # ankle exoskeleton, paretic side: torque at equally spaced nodes over the cycle
    exo_min_nodes: int = 4
    exo_max_nodes: int = 24
    exo_peak_torque: float = 0.3          # N m/kg, |torque| at every node
    exo_positive_power: float = 0.15      # W/kg, mean positive power over the predicted cycle
    # functional electrical stimulation of paretic muscles
    fes_max_muscles: int = 3
    fes_max_amplitude: float = 0.3        # added excitation (0-1 scale)
    fes_max_windows: int = 2              # timing windows per muscle
    fes_min_window: float = 5.0           # % of the cycle
    # targeted strength training
    strength_max_muscles: int = 4
    strength_max_increase: float = 0.3    # fraction of the maximum isometric force
    # ankle-foot orthosis, paretic side (passive rotational spring)
    afo_max_stiffness: float = 4.0        # N m/rad/kg
    afo_neutral_angle: tuple = (-20.0, 20.0)  # deg, dorsiflexion positive
    # the submission file
    max_file_bytes: int = 16384
    max_text: int = 200                   # characters of team, contact, description
    max_team: int = 64


LIMITS = Limits()
