"""The one description of an optimal control problem: :class:`Problem`.

:func:`nmsm.ocp.track`, :func:`nmsm.ocp.verify` and :func:`nmsm.ocp.design` each build a
:class:`Problem` by keyword (variants with :func:`dataclasses.replace`), and
:func:`nmsm.ocp.transcription.solve_collocation` transcribes and solves it. Units: SI,
radians; N = mesh intervals, nf free coordinates, na actuated ones, nb loaded bodies.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: defaults of :func:`nmsm.ocp.track` (and the tracking settings of the command line)
DEFAULTS = dict(mesh_intervals=40, coordinate_error_deg=2.0, translation_error_m=0.01,
                moment_error=10.0, force_error=10.0, free_moment_error=5.0,
                jerk_error=1000.0, contact_threshold=10.0, max_iterations=500)


@dataclass
class Problem:
    """Everything the collocation transcription needs (build it by keyword).

    Required: the mesh, the start, the tracked targets with their allowable errors and the
    IPOPT options; every other field is an optional constraint or cost term, off by
    default.
    """
    n_intervals: int                  # N mesh intervals
    phase: np.ndarray                 # (N+1,) node phases in [0, 1]
    final_time: float                 # s; fixed value, or initial guess when free
    final_time_bounds: tuple | None   # (lower, upper) s; None: fixed final time
    load_points: np.ndarray           # (N+1, 3 nb) m, points of application (ground)
    contact: np.ndarray               # (N+1, nb) bool: a foot's reactions may be nonzero
    guess: dict                       # q u a tau G (+ c, strength, assist) (N+1 rows), jerk (N rows)
    coordinate_target: np.ndarray | None   # (N+1, nf) rad or m; None: untracked
    coordinate_error: np.ndarray      # (nf,) allowable errors, rad or m
    torque_target: np.ndarray | None  # (N+1, na) N m; None: untracked
    torque_error: float               # N m, allowable torque error
    grf_target: np.ndarray | None     # (N+1, 6 nb) N, N m; None: untracked
    grf_error: np.ndarray             # (6 nb,) N (forces), N m (free moments)
    jerk_error: np.ndarray            # (nf,) rad/s^3 or m/s^3
    periodic_exclude: list            # coordinates without periodicity (the forward translation)
    ipopt: dict                       # IPOPT options without the "ipopt." prefix; max_iter, expand
    target_period: float | None = None   # s: targets are functions of time over this duration (verification)
    fixed_start: dict = field(default_factory=dict)   # coordinate -> value at t = 0 (rad or m)
    moving_points: bool = False   # load points given in the loaded bodies' frames
    speed_goal: dict = field(default_factory=dict)   # coordinate -> mean speed over the cycle (m/s)
    torque_limits: dict = field(default_factory=dict)   # actuated coordinate -> (lower, upper) N m
    coordinate_bounds: tuple | None = None   # (lower (nf,), upper (nf,)) rad or m
    muscles: "MuscleActuation | None" = None   # synergy-driven muscles (guess needs "c")
    synergy_target: np.ndarray | None = None   # (N+1, n_synergies) synergy activations
    synergy_error: float = 1.0                 # allowable synergy activation error
    torque_tracked: list | None = None         # actuated indices whose torques are tracked; None: all
    foot_contact: "ContactModel | None" = None  # modeled ground reactions (G = the model's)
    strength_variables: list = field(default_factory=list)   # muscles whose strength is optimized
    strength_bounds: np.ndarray | None = None  # (n_variables, 2) lower, upper scale
    activation_effort_error: float | None = None   # cost mean((a / e_a)^2) over muscles, nodes
    assistive_torques: dict = field(default_factory=dict)   # muscle coordinate -> bound (N m)
    assistive_nodes: int = 6                   # periodic piecewise-linear knots over the cycle
    prescribed_torques: dict = field(default_factory=dict)   # muscle coordinate -> (N+1,) N m
    orthoses: dict = field(default_factory=dict)   # muscle coordinate -> (k N m/rad, q0 rad)
    added_excitation: np.ndarray | None = None    # (N+1, n_muscles), added to W^T c
    activation_target: np.ndarray | None = None   # (N+1, n_tracked) muscle activations
    activation_tracked: list = field(default_factory=list)   # muscle indices tracked
    activation_error: float = 1.0              # allowable activation error
    metabolic: dict | None = None              # see nmsm.ocp.costs.metabolic_settings
    extra_cost: "ca.Function | None" = None    # f(q, u, a, tau, G, c) -> scalar, one node
    extra_cost_weight: float = 1.0
