"""Treatment optimization by direct collocation (CasADi + IPOPT): tracking and verification.

One gait cycle of duration ``T`` is cut into ``N`` mesh intervals of length ``h = T / N``.
At the ``N + 1`` nodes the states are the free coordinates ``q`` (unlocked, not coupled;
rad or m), their speeds ``u = q'`` and accelerations ``a = q''``; on each interval the
control is a constant jerk ``j = q'''``, so the triple integrator is integrated exactly::

    q_k+1 = q_k + h u_k + h^2/2 a_k + h^3/6 j_k
    u_k+1 = u_k + h a_k + h^2/2 j_k
    a_k+1 = a_k + h j_k

(the jerk-controlled inverse formulation of the reference pipeline). Inverse dynamics
from :mod:`nmsm.dynamics` gives the generalized forces ``tau(q, u, a, loads)`` at every
node; coupled coordinates follow their couplers and locked coordinates stay at their
locked values, and the full-model forces are projected on the free coordinates
(``tau_free = (d q_full / d q_free)^T tau_full``, virtual work).

Torque-driven problem, controls ``j``, joint torques ``tau_act`` (N m) at the nodes of the
actuated coordinates, and the ground reactions on each loaded body (force and free moment
at the measured point of application, in ground). Constraints:

- dynamic consistency: the generalized forces of the root joint (pelvis residual forces
  and moments) are zero at every node;
- actuated coordinates: ``tau_act = tau(q, u, a, loads)``;
- ground reactions are zero where the measured force is below ``contact_threshold``;
- periodicity: ``q_N = q_0`` (the root's forward translation excluded), ``u_N = u_0`` and
  ground reactions ``G_N = G_0``.

Cost: the mean over nodes of squared errors, each term divided by an allowable error and
averaged over its components::

    J = mean((q - q_exp) / e_q)^2 + mean((tau_act - tau_id,exp) / e_tau)^2
        + mean((G - G_exp) / e_G)^2 + mean(j / e_j)^2

The measured ground reactions are tracked rather than imposed: measured loads with
periodic kinematics and zero pelvis residuals are, in general, incompatible (their impulse
need not match the change of momentum), and the small adjustments keep the problem
feasible. The verification problem tracks only the tracking solution's controls (joint
torques and ground reactions, as functions of time) with free final time, starting from the
experimental motion and a perturbed final time; it must reproduce the tracking solution
(:func:`verify` explains the foot-fixed load points and anchors that make it well posed).
The design problem (:func:`design`) limits chosen joint torques (e.g. a weakened muscle
group) and asks every control to change as little as possible from a reference solution,
at the same mean speed and with free final time.

Modeled foot contact (``contact=`` :class:`ContactModel` in :func:`track`): the ground
reactions come from the personalized spring grids of GCP (:mod:`nmsm.gcp`,
:mod:`nmsm.contact`) instead of being controls. Every element is a point on a foot body
(hindfoot or toes) whose position and velocity follow from the skeleton's kinematics; its
force (with the treadmill belt speed of the GCP) acts on that body, and the summed loads
of each body are the only external loads of the inverse dynamics. Each foot's total
force and its moment about the measured point of application, ``G_f(q, u)``, are tracked
(same cost term and allowable errors); the variables ``G`` stay, tied to ``G_f`` by an
equality at every node, so the node function ``[tau; G_f](q, u, a)`` keeps the exact
node-wise derivatives. No contact threshold applies, and the reactions' periodicity is
not imposed (it follows from that of q and u).

From a shell: ``nmsm gcp`` writes one results folder per foot; ``contact_results =
["gcp_left", "gcp_right"]`` in the settings of ``nmsm track`` (folders relative to the
settings file, one per loaded body in the order of the external loads) tracks with those
spring grids. The saved solution.json records the folders (``settings["contact"]``,
absolute paths), so ``nmsm verify`` and ``nmsm design`` with an empty ``contact_results``
use the same feet (or give the folders again, e.g. after moving them); a result solved
with free reactions stays free (:func:`run_settings`, :func:`_settings_contact`).

Synergy-driven problem (``muscles=`` :class:`MuscleActuation` in :func:`track` and
:func:`verify`): the muscle-actuated coordinates (e.g. the right leg's hip flexion, knee
and ankle) are driven by muscles whose activations are built from fixed synergy vectors
``W`` (n_synergies x n_muscles, from NCP) and synergy-activation controls ``c >= 0`` at the
nodes, ``a = W^T c`` within [0, 1]. Kinetic consistency at every node::

    tau_id,j(q, u, a, loads) = sum_m r_mj(q) F_m(a_m, l_m(q), v_m(q, u))

with lengths, moment arms and velocities from the polynomial surrogate
(:mod:`nmsm.surrogate`) and the rigid-tendon tendon force of :mod:`nmsm.muscle`; the other
coordinates stay torque-driven. The cost adds ``mean((c - c_ncp) / e_c)^2``, tracking the
NCP synergy activations. The synergy-driven verification tracks only the tracking's
synergy activations, the remaining torques and the ground reactions, with the coordinates
the muscles span held within the box the surrogate was fitted on. The synergy-driven
design scales chosen muscles' maximum isometric forces (fixed, 0 = removed, or as
optimization variables within bounds) and asks the synergy activations, with the other
controls, to change as little as possible from a reference solution.

Optional cost terms (:func:`track`, :func:`design`; ``extra_cost`` also :func:`verify`):
tracking of muscle activations, ``mean((a - a_target) / e_a)^2`` over the tracked muscles
and nodes; the muscles' metabolic cost, ``(E / e_E)^2`` with E the smooth metabolic energy
of the synergy-driven muscles over the cycle (:mod:`nmsm.metabolics`, activation =
excitation, trapezoidal rule on the nodes) per body mass and distance (J/kg/m) or time
(W/kg); and a user-supplied CasADi term of one node's variables, averaged over the nodes
with a weight. They enter the cost like the other terms (exact derivatives).

IPOPT (MUMPS) solves with exact first and second derivatives; the constraint Jacobian and
the Hessian of the Lagrangian are assembled node by node (:func:`_derivative_functions`). A solution is returned only
when IPOPT reports convergence; otherwise :class:`nmsm.errors.SolverError` is raised.
Units: SI, radians.
"""
from __future__ import annotations

import json
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from . import dynamics, io
from .errors import DataError, ModelError, SettingsError, SolverError
from .runtime import Checkpoint, phase_logger, progress, write_json

__all__ = ["GaitData", "TorqueDrivenModel", "TrackingResult", "load_gait_data",
           "FootContact", "ContactModel", "sample_foot_contact",
           "track", "verify", "design", "SETTINGS_TEMPLATE", "run_settings",
           "MuscleActuation", "SynergyTrackingResult", "sample_muscle_actuation",
           "gait_measures", "TEMPLATES", "load_result", "muscle_metabolic_rate", "result_metabolic_cost",
           "METABOLIC_MODELS"]


# ----------------------------------------------------------------------------- data
@dataclass
class GaitData:
    """One measured gait cycle.

    ``coordinates``: (n, n_model_coordinates) in the model's coordinate order (rad, m);
    ``loads``: (n, 9 * n_bodies), per body force (N), point (m) and free moment (N m), all
    in ground, in the order of ``load_bodies``.
    """
    time: np.ndarray
    coordinate_names: list
    coordinates: np.ndarray
    load_bodies: list
    loads: np.ndarray
    source: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(self.time[-1] - self.time[0])


def load_gait_data(model, coordinates_file, ground_reactions_file=None,
                   external_loads_file=None) -> GaitData:
    """Gait cycle from an IK file (.sto/.mot, degrees converted) and measured loads.

    ``external_loads_file``: OpenSim ExternalLoads .xml naming which body gets which force
    columns of ``ground_reactions_file``; the loads are interpolated to the IK times.
    """
    sk = dynamics.Skeleton.from_osim(model)
    ik = io.read_storage(coordinates_file, model=str(model), to_radians=True)
    missing = [c for c in sk.coordinate_names if c not in ik.columns]
    if missing:
        raise DataError(f"coordinates of the model missing: {missing}", path=coordinates_file,
                        column=missing[0])
    time = ik.index.to_numpy(dtype=float)
    q = ik[sk.coordinate_names].to_numpy(dtype=float)
    bodies, loads = [], np.zeros((len(time), 0))
    if (ground_reactions_file is None) != (external_loads_file is None):
        raise SettingsError("give both a ground reactions file and an external loads .xml, "
                            "or neither")
    if ground_reactions_file is not None:
        grf = io.read_storage(ground_reactions_file)
        gt = grf.index.to_numpy(dtype=float)
        if gt[0] > time[0] + 1e-9 or gt[-1] < time[-1] - 1e-9:
            raise DataError(f"ground reactions cover {gt[0]}-{gt[-1]} s, the coordinates "
                            f"{time[0]}-{time[-1]} s", path=ground_reactions_file)
        table = {c: np.interp(time, gt, grf[c].to_numpy(dtype=float)) for c in grf.columns}
        blocks = []
        for ld in dynamics.external_loads_from_xml(external_loads_file, table):
            if ld.body not in sk.body_names:
                raise ModelError(f"{external_loads_file}: body '{ld.body}' is not in {model}")
            bodies.append(ld.body)
            blocks.append(np.hstack([ld.force, ld.point, ld.torque]))
        loads = np.hstack(blocks)
    return GaitData(time, list(sk.coordinate_names), q, bodies, loads,
                    dict(model=str(model), coordinates=str(coordinates_file),
                         ground_reactions=str(ground_reactions_file),
                         external_loads=str(external_loads_file)))


# ----------------------------------------------------------------------------- model
class TorqueDrivenModel:
    """Skeleton reduced to its free coordinates, with CasADi inverse dynamics on them.

    Free coordinates: unlocked and not coupled. Residual coordinates: those of the joint
    attached to ground (the pelvis); the others are actuated by joint torques.
    """

    def __init__(self, model, load_bodies=()):
        self.skeleton = sk = model if isinstance(model, dynamics.Skeleton) else \
            dynamics.Skeleton.from_osim(model)
        self.load_bodies = list(load_bodies)
        dependent = {c.dependent for c in sk.couplers}
        self.free = [c.name for c in sk.coordinates if not c.locked and c.name not in dependent]
        root = [j for j in sk.joints if j.parent_body == sk.ground]
        if len(root) != 1:
            raise ModelError(f"{sk.path}: one joint to ground is needed, found "
                             f"{[j.name for j in root]}")
        self.residual = [c for c in root[0].coordinates if c in self.free]
        self.actuated = [c for c in self.free if c not in self.residual]
        self.rotational = np.array([sk.coordinates[sk._index[c]].motion_type == "rotational"
                                    for c in self.free])
        n, nf = sk.n_coordinates, len(self.free)
        E = np.zeros((n, nf))
        for k, name in enumerate(self.free):
            E[sk._index[name], k] = 1.0
        base = np.array([c.default_value if c.locked else 0.0 for c in sk.coordinates])
        self._E, self._base = E, base
        q, u, a = ca.SX.sym("q", nf), ca.SX.sym("u", nf), ca.SX.sym("a", nf)
        loads = ca.SX.sym("loads", 9 * len(self.load_bodies))
        q_full = sk.casadi_couplers()(E @ q + base)
        Jc = ca.jacobian(q_full, q)
        u_full = Jc @ u
        a_full = Jc @ a + ca.jtimes(u_full, q, u)
        tau_full = sk.casadi_inverse_dynamics(self.load_bodies)(q_full, u_full, a_full, loads,
                                                                ca.DM(0, 1))
        self.inverse_dynamics = ca.Function("reduced_inverse_dynamics", [q, u, a, loads],
                                            [Jc.T @ tau_full], ["q", "u", "a", "loads"], ["tau"])
        self.full_state = ca.Function("full_state", [q, u, a], [q_full, u_full, a_full])
        self.index = {c: i for i, c in enumerate(self.free)}
        self.residual_index = [self.index[c] for c in self.residual]
        self.actuated_index = [self.index[c] for c in self.actuated]

    def moving_point_dynamics(self):
        """Like :attr:`inverse_dynamics`, but each load's point is given in its body's frame
        (m) and moves with the body: Function (q, u, a, loads) -> tau_free."""
        if getattr(self, "_moving", None) is None:
            sk, nf, nb = self.skeleton, len(self.free), len(self.load_bodies)
            q, u, a = ca.SX.sym("q", nf), ca.SX.sym("u", nf), ca.SX.sym("a", nf)
            loads = ca.SX.sym("loads", 9 * nb)
            q_full = self.full_state(q, u, a)[0]
            ground = []
            for k, body in enumerate(self.load_bodies):
                point = sk.casadi_point_kinematics(body)(q_full, ca.SX.zeros(sk.n_coordinates),
                                                         loads[9 * k + 3:9 * k + 6], ca.DM(0, 1))[0]
                ground += [loads[9 * k:9 * k + 3], point, loads[9 * k + 6:9 * k + 9]]
            tau = self.inverse_dynamics(q, u, a, ca.vertcat(*ground) if ground else ca.SX(0, 1))
            self._moving = ca.Function("moving_point_inverse_dynamics", [q, u, a, loads], [tau],
                                       ["q", "u", "a", "loads"], ["tau"])
            self._ground_points = ca.Function("ground_points", [q, loads],
                                              [ca.vertcat(*ground[1::3]) if ground else ca.SX(0, 1)])
        return self._moving

    def ground_points(self, q, local_loads) -> np.ndarray:
        """Ground positions (n, 3 nb) of load points given in body frames (inside loads)."""
        self.moving_point_dynamics()
        q = np.atleast_2d(q)
        return np.asarray(self._ground_points.map(q.shape[0])(q.T, np.atleast_2d(local_loads).T)).T

    def node_derivatives(self, moving_points=False):
        """SX Functions of one node's scaled variables ``x = [q, u, a, G] / D``:
        ``jacobian(x, points, D) -> d tau / d x`` and ``hessian(x, points, D, w) ->
        d^2 (w . tau) / d x^2`` (exact; built once per model, ~ seconds). With
        ``moving_points`` the points are in the loaded bodies' frames."""
        cache = getattr(self, "_node_derivatives", {})
        self._node_derivatives = cache
        if moving_points not in cache:
            nf, nb = len(self.free), len(self.load_bodies)
            nd = 3 * nf + 6 * nb
            x, D = ca.SX.sym("x", nd), ca.SX.sym("D", nd)
            P, w = ca.SX.sym("points", 3 * nb), ca.SX.sym("w", nf)
            y = x * D
            q, u, a, G = y[:nf], y[nf:2 * nf], y[2 * nf:3 * nf], y[3 * nf:]
            loads = []
            for k in range(nb):
                loads += [G[6 * k:6 * k + 3], P[3 * k:3 * k + 3], G[6 * k + 3:6 * k + 6]]
            fn = self.moving_point_dynamics() if moving_points else self.inverse_dynamics
            tau = fn(q, u, a, ca.vertcat(*loads) if loads else ca.SX(0, 1))
            jac = ca.Function("node_jacobian", [x, P, D], [ca.jacobian(tau, x)])
            hess = ca.Function("node_hessian", [x, P, D, w],
                               [ca.hessian(ca.dot(w, tau), x)[0]])
            cache[moving_points] = (jac, hess)
        return cache[moving_points]

    def root_translations(self) -> list:
        """The translational coordinates of the joint to ground (pelvis_tx, _ty, _tz)."""
        return [c for c in self.residual
                if self.skeleton.coordinates[self.skeleton._index[c]].motion_type == "translational"]

    def forward_translation(self) -> str | None:
        """The root coordinate that advances over a cycle (pelvis_tx; largest travel)."""
        trans = [c for c in self.residual
                 if self.skeleton.coordinates[self.skeleton._index[c]].motion_type == "translational"]
        return trans[0] if trans else None

    def free_from_full(self, q_full) -> np.ndarray:
        return np.asarray(q_full, dtype=float)[:, [self.skeleton._index[c] for c in self.free]]

    def full(self, q, u=None, a=None):
        """Full-model coordinates (and speeds, accelerations) from free ones, (n, n_model)."""
        q = np.atleast_2d(q)
        u = np.zeros_like(q) if u is None else np.atleast_2d(u)
        a = np.zeros_like(q) if a is None else np.atleast_2d(a)
        out = [np.asarray(r).T for r in self.full_state.map(q.shape[0])(q.T, u.T, a.T)]
        return out

    def moments(self, q, u, a, loads) -> np.ndarray:
        """Generalized forces on the free coordinates, (n, n_free) (N m, N)."""
        q = np.atleast_2d(q)
        f = self.inverse_dynamics.map(q.shape[0])
        return np.asarray(f(q.T, np.atleast_2d(u).T, np.atleast_2d(a).T,
                            np.atleast_2d(loads).T)).T



# ----------------------------------------------------------------------------- contact
@dataclass
class FootContact:
    """One foot's personalized spring grid (from GCP): elements fixed on its bodies.

    ``element_bodies``: the body of each element (hindfoot or toes); ``locations``:
    (n, 3) element points in those bodies' frames (m); ``stiffness`` (n,, N/m) and
    ``resting_length`` (n,, m) per element; ``dissipation`` (s/m), ``dynamic_friction``,
    ``viscous_friction`` (s/m) and ``latch_velocity`` (m/s) shared; ``belt_speed`` (m/s):
    a treadmill belt moving in -x (0 overground), as in :func:`nmsm.contact.element_force`.
    """
    hindfoot_body: str
    toes_body: str
    element_bodies: list
    locations: np.ndarray
    stiffness: np.ndarray
    resting_length: np.ndarray
    dissipation: float
    dynamic_friction: float
    viscous_friction: float
    latch_velocity: float
    belt_speed: float = 0.0
    source: str = ""

    def __post_init__(self):
        self.locations = np.atleast_2d(np.asarray(self.locations, dtype=float))
        self.stiffness = np.asarray(self.stiffness, dtype=float).ravel()
        self.resting_length = np.broadcast_to(np.asarray(self.resting_length, dtype=float),
                                              self.stiffness.shape).copy()
        n = len(self.element_bodies)
        if self.locations.shape != (n, 3) or self.stiffness.shape != (n,):
            raise DataError(f"foot contact ({self.source or self.hindfoot_body}): "
                            f"{n} elements, but locations {self.locations.shape} and "
                            f"stiffness {self.stiffness.shape}")
        wrong = [b for b in self.element_bodies if b not in (self.hindfoot_body, self.toes_body)]
        if wrong:
            raise ModelError(f"foot contact ({self.source or self.hindfoot_body}): element "
                             f"body '{wrong[0]}' is neither {self.hindfoot_body} nor "
                             f"{self.toes_body}")

    @classmethod
    def from_gcp(cls, result) -> "FootContact":
        """From a :class:`nmsm.gcp.GCPResult` (its calibrated belt speed included)."""
        p = result.parameters
        return cls(result.grid.hindfoot_body, result.grid.toes_body, list(result.grid.body),
                   np.array(result.grid.location), np.array(p.stiffness),
                   np.array(p.element_resting_lengths()), float(p.dissipation),
                   float(p.dynamic_friction), float(p.viscous_friction),
                   float(p.latch_velocity), float(result.belt_speed), str(result.model))

    @classmethod
    def from_folder(cls, folder) -> "FootContact":
        """From a saved GCP results folder (``personalization.json`` and its tables)."""
        from .gcp import GCPResult

        foot = cls.from_gcp(GCPResult.load(folder))
        foot.source = str(folder)
        return foot


class ContactModel:
    """Modeled ground reactions of spring-grid feet on a :class:`TorqueDrivenModel`.

    ``feet``: one :class:`FootContact` (or GCP result, or GCP results folder) per loaded
    body of ``model`` (its hindfoot body is the body that gets the measured reactions,
    e.g. ``calcn_l`` and ``calcn_r``); ``model`` given as a path loads the feet's
    hindfoot bodies in the feet's order. Element points move with the full model's foot
    bodies; the element forces (:func:`nmsm.contact.element_force`) act on the hindfoot
    and toes bodies. CasADi Functions of the free coordinates and speeds (rad, m, rad/s,
    m/s):

    - :attr:`elements`: (q, u) -> element forces and positions (n_elements x 3, ground);
    - :attr:`body_loads`: (q, u) -> per body of :attr:`bodies` the total force (N), the
      body origin (m) and the moment about it (N m), in ground, (9 n_bodies,);
    - :attr:`foot_reactions`: (q, u, points) -> per foot the total force and its moment
      about a given point (3 per foot, ground), (6 n_feet,), in ``model.load_bodies`` order;
    - :attr:`inverse_dynamics`: (q, u, a) -> generalized forces on the free coordinates
      with the modeled contact loads as the only external loads.
    """

    def __init__(self, model, feet):
        from . import contact

        feet = [f if isinstance(f, FootContact) else
                FootContact.from_gcp(f) if hasattr(f, "grid") else FootContact.from_folder(f)
                for f in feet]
        # a model path: the feet's hindfoot bodies are the loaded bodies, in the feet's order
        self.model = model = model if isinstance(model, TorqueDrivenModel) else \
            TorqueDrivenModel(model, [f.hindfoot_body for f in feet])
        by_body = {f.hindfoot_body: f for f in feet}
        if len(by_body) != len(feet):
            raise SettingsError("two foot contact models on the same hindfoot body")
        sk = model.skeleton
        for f in feet:
            for b in (f.hindfoot_body, f.toes_body):
                if b not in sk.body_names:
                    raise ModelError(f"{sk.path}: no body '{b}' for the foot contact model "
                                     f"{f.source or f.hindfoot_body}")
        missing = [b for b in model.load_bodies if b not in by_body]
        extra = [b for b in by_body if b not in model.load_bodies]
        if missing or extra:
            raise SettingsError(f"foot contact models are for {list(by_body)}, the measured "
                                f"loads act on {model.load_bodies}: one foot per loaded body")
        self.feet = [by_body[b] for b in model.load_bodies]
        self.bodies = []
        for f in self.feet:
            self.bodies += [f.hindfoot_body, f.toes_body]
        nf = len(model.free)
        q, u, a = ca.SX.sym("q", nf), ca.SX.sym("u", nf), ca.SX.sym("a", nf)
        q_full, u_full, _ = model.full_state(q, u, ca.SX.zeros(nf))
        frames = {}
        for b in self.bodies:
            # point kinematics is affine in the point: origin + R r, v + (w x) R r
            fn = sk.casadi_point_kinematics(b)
            p0, v0 = fn(q_full, u_full, ca.DM.zeros(3), ca.DM(0, 1))
            cols = [fn(q_full, u_full, ca.DM(np.eye(3)[:, k]), ca.DM(0, 1)) for k in range(3)]
            frames[b] = (p0, v0, ca.horzcat(*[c[0] - p0 for c in cols]),
                         ca.horzcat(*[c[1] - v0 for c in cols]))
        forces, positions, loads = [], [], {b: [ca.SX.zeros(3), ca.SX.zeros(3)]
                                            for b in self.bodies}
        foot_forces = []
        for f in self.feet:
            pos, vel = [], []
            for body, loc in zip(f.element_bodies, f.locations):
                p0, v0, R, V = frames[body]
                pos.append((p0 + R @ ca.DM(loc)).T)
                vel.append((v0 + V @ ca.DM(loc)).T)
            pos, vel = ca.vertcat(*pos), ca.vertcat(*vel)
            F = contact.element_force(pos, vel, ca.DM(f.stiffness), f.dissipation,
                                      ca.DM(f.resting_length), f.dynamic_friction,
                                      f.viscous_friction, f.latch_velocity, f.belt_speed)
            for i, body in enumerate(f.element_bodies):
                arm = pos[i, :].T - frames[body][0]
                loads[body][0] += F[i, :].T
                loads[body][1] += ca.cross(arm, F[i, :].T)
            forces.append(F)
            positions.append(pos)
            foot_forces.append((F, pos))
        self.elements = ca.Function("contact_elements", [q, u],
                                    [ca.vertcat(*forces), ca.vertcat(*positions)],
                                    ["q", "u"], ["forces", "positions"])
        body_loads = ca.vertcat(*[ca.vertcat(loads[b][0], frames[b][0], loads[b][1])
                                  for b in self.bodies])
        self.body_loads = ca.Function("contact_body_loads", [q, u], [body_loads],
                                      ["q", "u"], ["loads"])
        P = ca.SX.sym("points", 3 * len(self.feet))
        reactions = []
        for k, (F, pos) in enumerate(foot_forces):
            arm = pos - ca.repmat(P[3 * k:3 * k + 3].T, pos.shape[0], 1)
            M = ca.sum1(ca.horzcat(arm[:, 1] * F[:, 2] - arm[:, 2] * F[:, 1],
                                   arm[:, 2] * F[:, 0] - arm[:, 0] * F[:, 2],
                                   arm[:, 0] * F[:, 1] - arm[:, 1] * F[:, 0]))
            reactions += [ca.sum1(F).T, M.T]
        G = ca.vertcat(*reactions)
        self.foot_reactions = ca.Function("contact_foot_reactions", [q, u, P], [G],
                                          ["q", "u", "points"], ["reactions"])
        self._loaded = TorqueDrivenModel(sk, self.bodies)
        tau = self._loaded.inverse_dynamics(q, u, a, body_loads)
        self.inverse_dynamics = ca.Function("contact_inverse_dynamics", [q, u, a], [tau],
                                            ["q", "u", "a"], ["tau"])
        self._node = ca.Function("contact_node", [q, u, a, P], [ca.vertcat(tau, G)],
                                 ["q", "u", "a", "points"], ["tau_and_reactions"])
        self._node_derivatives = None

    @property
    def n_elements(self) -> int:
        return sum(len(f.element_bodies) for f in self.feet)

    def node_derivatives(self):
        """SX Functions of one node's scaled variables ``x = [q, u, a] / D``:
        ``jacobian(x, points, D)`` and ``hessian(x, points, D, w)`` of the node outputs
        [tau (nf); foot reactions (6 n_feet)] (exact, built once)."""
        if self._node_derivatives is None:
            nf, nfeet = len(self.model.free), len(self.feet)
            x, D = ca.SX.sym("x", 3 * nf), ca.SX.sym("D", 3 * nf)
            P, w = ca.SX.sym("points", 3 * nfeet), ca.SX.sym("w", nf + 6 * nfeet)
            y = x * D
            out = self._node(y[:nf], y[nf:2 * nf], y[2 * nf:], P)
            jac = ca.Function("contact_node_jacobian", [x, P, D], [ca.jacobian(out, x)])
            hess = ca.Function("contact_node_hessian", [x, P, D, w],
                               [ca.hessian(ca.dot(w, out), x)[0]])
            self._node_derivatives = (jac, hess)
        return self._node_derivatives

    def _mapped(self, fn, *args):
        n = np.atleast_2d(args[0]).shape[0]
        out = fn.map(n)(*[np.atleast_2d(x).T for x in args])
        return [np.asarray(o).T for o in (out if isinstance(out, (list, tuple)) else [out])]

    def reactions(self, q, u, points) -> np.ndarray:
        """Modeled foot reactions (n, 6 n_feet): force (N) and moment (N m) about
        ``points`` (n, 3 n_feet), ground."""
        return self._mapped(self.foot_reactions, q, u, points)[0]

    def loads(self, q, u) -> np.ndarray:
        """Per-body loads (n, 9 n_bodies) of :attr:`body_loads` at nodes."""
        return self._mapped(self.body_loads, q, u)[0]

    def element_forces(self, q, u):
        """Element forces and positions (n, n_elements, 3) each (N, m; ground)."""
        q = np.atleast_2d(q)
        out = [self.elements(qi, ui) for qi, ui in zip(q, np.atleast_2d(u))]
        return (np.array([np.asarray(f) for f, _ in out]),
                np.array([np.asarray(p) for _, p in out]))

    def moments(self, q, u, a) -> np.ndarray:
        """Generalized forces on the free coordinates (n, nf) with the modeled contact."""
        return self._mapped(self.inverse_dynamics, q, u, a)[0]


def load_sample_gait_data():
    """The shipped sample cycle (gait_1) on the scaled full-body model: (model path, GaitData)."""
    from .datasets import uf_subject_3

    root = uf_subject_3()
    model = root / "models" / "UF_Subject_3_Scaled.osim"
    data = load_gait_data(model, root / "preprocessed" / "IKData" / "gait_1.sto",
                          root / "preprocessed" / "GRFData" / "gait_1.sto",
                          root / "settings" / "ExternalForces.xml")
    return model, data

def sample_foot_contact(model=None, quick=True, results_dir=None, show_progress=False) -> list:
    """Personalized spring grids of both feet of the sample subject, calibrated by GCP
    (:func:`nmsm.gcp.run`, :func:`nmsm.gcp.sample_settings`) on ``model`` (default: the
    scaled model of :func:`load_sample_gait_data`, so the grids sit where the tracking
    puts the feet). The GCP motion is the sample IK as the tracking model sees it: locked
    coordinates at their locked values (the toe joints at -10 degrees, where IK has -28 to
    -7), coupled ones from their couplers. ``quick``: :func:`nmsm.gcp.quick_stages` (about
    20 s per foot) instead of the three default stages. ``results_dir``: the two results
    folders go to ``<results_dir>/gcp_left`` and ``gcp_right``. Returns [left GCPResult,
    right GCPResult].
    """
    from .cache import cached
    from .datasets import uf_subject_3

    root = uf_subject_3()
    model = root / "models" / "UF_Subject_3_Scaled.osim" if model is None else Path(model)
    if results_dir is not None:      # results folders are written: always computed
        return _sample_foot_contact(root, model, quick, results_dir, show_progress)
    return cached("sample_foot_contact", {"quick": bool(quick)},
                  lambda: _sample_foot_contact(root, model, quick, None, show_progress),
                  files=[root, model])


def _sample_foot_contact(root, model, quick, results_dir, show_progress) -> list:
    import tempfile

    from . import gcp

    tm = TorqueDrivenModel(model)
    ik = io.read_storage(root / "preprocessed" / "IKData" / "gait_1.sto", model=str(model),
                         to_radians=True)
    q_full = tm.full(tm.free_from_full(ik[tm.skeleton.coordinate_names].to_numpy(float)))[0]
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        motion = Path(tmp) / "gait_1_tracking_model.sto"
        io.write_storage(motion, pd.DataFrame(q_full, index=ik.index,
                                              columns=tm.skeleton.coordinate_names),
                         name="gait_1_tracking_model")
        for side in ("left", "right"):
            folder = None if results_dir is None else Path(results_dir) / f"gcp_{side}"
            settings = dict(gcp.sample_settings(side, model=model), motion=str(motion))
            out.append(gcp.run(settings, results_dir=folder,
                               stages=gcp.quick_stages() if quick else None,
                               show_progress=show_progress))
    return out


def _derivatives(time, q):
    """Values, first and second derivatives (quintic interpolating spline, as OpenSim ID)."""
    return dynamics.quintic_spline_derivatives(time, q)


def _resample(time, values, new_time, kind="cubic"):
    from scipy.interpolate import CubicSpline

    if kind == "linear":
        return np.column_stack([np.interp(new_time, time, v) for v in np.atleast_2d(values.T)])
    return CubicSpline(time, values, axis=0)(new_time)


# ----------------------------------------------------------------------------- muscles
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
        from .muscle import MuscleParameters
        from .surrogate import MuscleSurrogate

        path = Path(path)
        if not path.is_file():
            raise DataError("muscles file not found", path=path)
        try:
            d = json.loads(path.read_text())
            return cls(d["coordinates"], MuscleSurrogate.from_dict(d["surrogate"], str(path)),
                       MuscleParameters(**{k: (v if k == "names" else np.asarray(v, float))
                                           for k, v in d["parameters"].items()}),
                       np.asarray(d["synergy_weights"], dtype=float), d["pennation"],
                       d.get("strength", {}))
        except json.JSONDecodeError as exc:
            raise DataError(f"not valid JSON: {exc}", path=path) from None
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

    def casadi_function(self, model: "TorqueDrivenModel", variable_strength=()) -> ca.Function:
        """Function (q, u, c) -> (muscle moments on :attr:`coordinates` (N m), activations)
        of one node; q, u the model's free coordinates and speeds. Tendon forces are scaled
        by :attr:`strength`; with ``variable_strength`` (muscle names) the function takes a
        fourth input, the strength scales of those muscles (replacing their fixed ones)."""
        from .muscle import muscle_tendon_force

        self.check(model)
        nf = len(model.free)
        q, u, c = ca.SX.sym("q", nf), ca.SX.sym("u", nf), ca.SX.sym("c", self.n_synergies)
        cols = [model.index[n] for n in self.surrogate.coordinate_names]
        length, arms, velocity = self.surrogate.casadi_functions()["geometry"](q[cols], u[cols])
        activation = ca.DM(self.synergy_weights.T) @ c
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
        moments = arms.T @ (force.T * scale)
        rows = [self.surrogate.coordinate_names.index(n) for n in self.coordinates]
        return ca.Function("muscle_moments", inputs, [moments[rows], activation],
                           names, ["moments", "activations"])

    def evaluate(self, model, q, u, c):
        """Muscle moments (n, n_coordinates) and activations (n, n_muscles) at nodes."""
        f = self.casadi_function(model).map(np.atleast_2d(q).shape[0])
        moments, activation = f(np.atleast_2d(q).T, np.atleast_2d(u).T, np.atleast_2d(c).T)
        return np.asarray(moments).T, np.asarray(activation).T


def sample_muscle_actuation(n_synergies=3, n_samples=600, max_degree=4, show_progress=False):
    """The sample subject's right leg, synergy-driven: the 9 muscles of
    ``UF_Subject_3_reduced_muscles.osim`` (skeleton = the scaled model) on hip flexion,
    knee and ankle, a polynomial surrogate in every coordinate they span (hip flexion,
    adduction and rotation, knee, ankle, subtalar) fitted on ``n_samples`` OpenSim poses
    around gait_1, and the calibrated parameters and the ``n_synergies`` (3 or 4) synergy vectors
    of the reference NCP (``reference_results/ncp/NCPResultsV1`` or ``V2``). Returns
    (MuscleActuation, its synergy activations as a DataFrame indexed by time)."""
    from .cache import cached
    from .datasets import uf_subject_3

    if n_synergies not in (3, 4):
        raise SettingsError(f"the sample NCP results have 3 or 4 synergies, not {n_synergies}")
    root = uf_subject_3()
    return cached("sample_muscle_actuation",
                  {"n_synergies": int(n_synergies), "n_samples": int(n_samples),
                   "max_degree": int(max_degree)},
                  lambda: _sample_muscle_actuation(root, n_synergies, n_samples, max_degree,
                                                   show_progress), files=[root])


def _sample_muscle_actuation(root, n_synergies, n_samples, max_degree, show_progress):
    from . import ncp
    from .surrogate import fit_surrogate

    reference = root / "reference_results" / "ncp" / f"NCPResultsV{n_synergies - 2}"
    data = ncp.sample_data("reference_ncp")
    parameters = ncp.read_osimx_parameters(
        reference / "UF_Subject_3_reduced_muscles_mtp_ncp.osimx", data.parameters)
    model = root / "models" / "UF_Subject_3_reduced_muscles.osim"
    ik = io.read_storage(root / "preprocessed" / "IKData" / "gait_1.sto", model=str(model),
                         to_radians=True)
    from .opensim_bridge import call

    spanned = call("spanned_coordinates", str(model), list(data.muscles))
    coordinates = [c for c in ik.columns if any(c in v for v in spanned.values())]
    surrogate = fit_surrogate(model, data.muscles, coordinates, ik, n_samples=n_samples,
                              max_degree=max_degree, show_progress=show_progress)
    weights = io.read_storage(reference / "synergyWeights.sto")
    missing = [m for m in data.muscles if m not in weights.columns]
    if missing:
        raise DataError(f"no synergy weights for muscle(s) {missing}",
                        path=reference / "synergyWeights.sto")
    commands = io.read_storage(reference / "gait_1_synergyCommands.sto")
    return (MuscleActuation(list(data.coordinates), surrogate, parameters,
                            weights[data.muscles].to_numpy()), commands)


# ----------------------------------------------------------------------------- results
@dataclass
class TrackingResult:
    """A converged treatment optimization: states, controls, loads and fit metrics.

    Arrays are per node (``time``, N+1 rows) except ``jerk`` (per interval, N rows).
    ``ground_reactions``: per loaded body force (N) and free moment (N m) at
    ``load_points`` (m), in ground. Reference arrays are the tracked quantities at the
    nodes.
    """
    kind: str
    model: str
    coordinate_names: list
    actuated_names: list
    residual_names: list
    load_bodies: list
    time: np.ndarray
    coordinates: np.ndarray
    speeds: np.ndarray
    accelerations: np.ndarray
    jerk: np.ndarray
    torques: np.ndarray
    residuals: np.ndarray
    ground_reactions: np.ndarray
    load_points: np.ndarray
    reference_coordinates: np.ndarray
    reference_torques: np.ndarray
    reference_ground_reactions: np.ndarray
    solver: dict
    metrics: dict
    settings: dict

    @property
    def final_time(self) -> float:
        return float(self.time[-1] - self.time[0])

    _ARRAYS = ("time", "coordinates", "speeds", "accelerations", "jerk", "torques",
               "residuals", "ground_reactions", "load_points", "reference_coordinates",
               "reference_torques", "reference_ground_reactions")

    def ground_reaction_labels(self) -> list:
        labels = []
        for b in self.load_bodies:
            labels += [f"{b}_force_v{a}" for a in "xyz"] + [f"{b}_moment_m{a}" for a in "xyz"]
        return labels

    def save(self, folder) -> Path:
        """Write states, controls, moments and ground reactions as .sto plus solution.json."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        names = self.coordinate_names
        states = np.hstack([self.coordinates, self.speeds, self.accelerations])
        cols = names + [f"{c}_speed" for c in names] + [f"{c}_acceleration" for c in names]
        io.write_storage(folder / "states.sto", pd.DataFrame(states, index=self.time,
                                                             columns=cols))
        model = TorqueDrivenModel(self.model, self.load_bodies)
        q_full, _, _ = model.full(self.coordinates, self.speeds, self.accelerations)
        io.write_storage(folder / "coordinates.sto",
                         pd.DataFrame(q_full, index=self.time,
                                      columns=model.skeleton.coordinate_names), name="coordinates")
        jerk = np.vstack([self.jerk, self.jerk[-1:]])  # piecewise constant: repeat the last
        io.write_storage(folder / "controls.sto",
                         pd.DataFrame(np.hstack([jerk, self.torques]), index=self.time,
                                      columns=[f"{c}_jerk" for c in names] +
                                      [f"{c}_moment" for c in self.actuated_names]))
        io.write_storage(folder / "moments.sto",
                         pd.DataFrame(np.hstack([self.residuals, self.torques]), index=self.time,
                                      columns=[f"{c}_moment" for c in self.residual_names] +
                                      [f"{c}_moment" for c in self.actuated_names]))
        if self.load_bodies:
            grf = []
            for k in range(len(self.load_bodies)):
                g = self.ground_reactions[:, 6 * k:6 * k + 6]
                grf.append(np.hstack([g[:, :3], self.load_points[:, 3 * k:3 * k + 3], g[:, 3:]]))
            labels = []
            for b in self.load_bodies:
                labels += [f"{b}_force_v{a}" for a in "xyz"] + [f"{b}_force_p{a}" for a in "xyz"] \
                    + [f"{b}_moment_m{a}" for a in "xyz"]
            io.write_storage(folder / "ground_reactions.sto",
                             pd.DataFrame(np.hstack(grf), index=self.time, columns=labels))
        meta = {k: getattr(self, k) for k in ("kind", "model", "coordinate_names",
                                             "actuated_names", "residual_names", "load_bodies",
                                             "solver", "metrics", "settings")}
        meta["arrays"] = {k: np.asarray(getattr(self, k)).tolist() for k in self._ARRAYS}
        write_json(folder / "solution.json", meta)
        return folder

    @classmethod
    def load(cls, folder) -> "TrackingResult":
        path = Path(folder) / "solution.json"
        if not path.is_file():
            raise DataError("no solution.json in this folder", path=path)
        meta = json.loads(path.read_text())
        arrays = meta.pop("arrays")
        n = len(arrays["time"])
        kwargs = {}
        for k, v in arrays.items():
            a = np.asarray(v, dtype=float)
            rows = n - 1 if k == "jerk" else n
            kwargs[k] = a if k == "time" else (a.reshape(rows, -1) if a.size else np.zeros((rows, 0)))
        return cls(**meta, **kwargs)


@dataclass
class SynergyTrackingResult(TrackingResult):
    """A converged synergy-driven problem: a :class:`TrackingResult` plus, per node, the
    synergy activations (controls), muscle activations, muscle moments (N m) on
    ``muscle_coordinates`` and the tracked synergy activations."""
    muscle_names: list = field(default_factory=list)
    muscle_coordinates: list = field(default_factory=list)
    synergy_weights: list = field(default_factory=list)
    synergy_activations: np.ndarray = None
    activations: np.ndarray = None
    muscle_moments: np.ndarray = None
    reference_synergy_activations: np.ndarray = None

    _ARRAYS = TrackingResult._ARRAYS + ("synergy_activations", "activations", "muscle_moments",
                                        "reference_synergy_activations")

    def save(self, folder) -> Path:
        """As :meth:`TrackingResult.save`, plus activations.sto and synergy_activations.sto."""
        folder = super().save(folder)
        io.write_storage(folder / "activations.sto",
                         pd.DataFrame(self.activations, index=self.time,
                                      columns=self.muscle_names))
        io.write_storage(folder / "synergy_activations.sto",
                         pd.DataFrame(self.synergy_activations, index=self.time,
                                      columns=[f"synergy_{k + 1}" for k in
                                               range(self.synergy_activations.shape[1])]))
        meta = json.loads((folder / "solution.json").read_text())
        meta.update(muscle_names=self.muscle_names, muscle_coordinates=self.muscle_coordinates,
                    synergy_weights=np.asarray(self.synergy_weights).tolist())
        write_json(folder / "solution.json", meta)
        return folder


# ----------------------------------------------------------------------------- problem
@dataclass
class _Spec:
    """Everything the collocation builder needs (internal)."""
    n_intervals: int
    phase: np.ndarray                 # (N+1,) node phases in [0, 1]
    final_time: float                 # fixed value, or initial guess when free
    final_time_bounds: tuple | None   # None: fixed
    load_points: np.ndarray           # (N+1, 3 nb)
    contact: np.ndarray               # (N+1, nb) bool
    guess: dict                       # q u a tau G (N+1 rows), jerk (N rows)
    coordinate_target: np.ndarray | None
    coordinate_error: np.ndarray      # (nf,)
    torque_target: np.ndarray | None
    torque_error: float
    grf_target: np.ndarray | None
    grf_error: np.ndarray             # (6 nb,)
    jerk_error: np.ndarray            # (nf,)
    periodic_exclude: list
    ipopt: dict
    target_period: float | None = None   # targets are functions of time over this duration (verification)
    fixed_start: dict = field(default_factory=dict)   # coordinate -> value at t = 0
    moving_points: bool = False   # load points given in the loaded bodies' frames
    speed_goal: dict = field(default_factory=dict)   # coordinate -> mean speed over the cycle
    torque_limits: dict = field(default_factory=dict)   # actuated coordinate -> (lower, upper) N m
    coordinate_bounds: tuple | None = None   # (lower (nf,), upper (nf,)) rad or m
    muscles: "MuscleActuation | None" = None   # synergy-driven muscles (guess needs "c")
    synergy_target: np.ndarray | None = None   # (N+1, n_synergies) synergy activations
    synergy_error: float = 1.0                 # allowable synergy activation error
    torque_tracked: list | None = None         # actuated indices whose torques are tracked
    foot_contact: "ContactModel | None" = None  # modeled ground reactions (G = the model's)
    strength_variables: list = field(default_factory=list)   # muscles whose strength is optimized
    strength_bounds: np.ndarray | None = None  # (n_variables, 2) lower, upper scale
    activation_effort_error: float | None = None   # cost mean((a / e_a)^2) over muscles, nodes
    assistive_torques: dict = field(default_factory=dict)   # muscle coordinate -> bound (N m)
    assistive_nodes: int = 6                   # periodic piecewise-linear knots over the cycle
    activation_target: np.ndarray | None = None   # (N+1, n_tracked) muscle activations
    activation_tracked: list = field(default_factory=list)   # muscle indices tracked
    activation_error: float = 1.0              # allowable activation error
    metabolic: dict | None = None              # see _metabolic_settings
    extra_cost: "ca.Function | None" = None    # f(q, u, a, tau, G, c) -> scalar, one node
    extra_cost_weight: float = 1.0


class _Monitor(ca.Callback):
    """IPOPT iteration callback: progress bar and periodic checkpoints of the iterate."""

    def __init__(self, nx, ng, checkpoint, every, bar, meta):
        ca.Callback.__init__(self)
        self.nx, self.ng = nx, ng
        self.checkpoint, self.every, self.bar, self.meta = checkpoint, every, bar, meta
        self.iteration = 0
        self.construct("nmsm_ocp_monitor", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        self.iteration += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(cost=float(arg[1]))
        if self.checkpoint is not None and self.iteration % self.every == 0:
            self.checkpoint.save({"x": np.asarray(arg[0]).ravel()},
                                 dict(self.meta, iteration=self.iteration))
        return [0]


def _time_based_target(values, final_time):
    """Targets sampled at t_k = k T0 / N (``values``: (N+1, k)), re-evaluated at the node
    times t_k = k h of a CasADi step h: the natural cubic spline through the samples
    (OpenSim's, linearly extrapolated; :func:`nmsm.dynamics.function_expression`), exact at
    h = T0/N. Returns f(h) -> (k, N+1)."""
    values = np.asarray(values, dtype=float)
    n = values.shape[0] - 1
    t = np.linspace(0.0, final_time, n + 1)

    x = ca.SX.sym("t")
    spline = ca.Function("spline", [x], [dynamics.spline_columns(t, values, x)])

    def evaluate(h):
        return ca.horzcat(*[spline(k * h) for k in range(n + 1)])

    return evaluate


def _solve(model: TorqueDrivenModel, spec: _Spec, name, results_dir=None, checkpoint_every=10,
           resume=True, show_progress=True):
    """Build and solve the collocation NLP; return a dict of the solution (physical units)."""
    logger = phase_logger("ocp", results_dir)
    N, nf, na = spec.n_intervals, len(model.free), len(model.actuated)
    nb = len(model.load_bodies)
    free_time = spec.final_time_bounds is not None
    g0 = spec.guess
    # variable scales (physical = scale * scaled)
    def scale_of(x, floor):
        return np.maximum(np.abs(np.asarray(x)).max(axis=0), floor)

    s_q = scale_of(g0["q"], 0.1)
    s_u = scale_of(g0["u"], 1.0)
    s_a = scale_of(g0["a"], 10.0)
    s_j = scale_of(g0["jerk"], 100.0)
    s_tau = scale_of(g0["tau"], 10.0) if na else np.zeros(0)
    s_G = np.tile(np.r_[[500.0] * 3, [50.0] * 3], nb)
    s_T = spec.final_time

    blocks = [("q", nf, N + 1, s_q), ("u", nf, N + 1, s_u), ("a", nf, N + 1, s_a),
              ("tau", na, N + 1, s_tau), ("G", 6 * nb, N + 1, s_G), ("jerk", nf, N, s_j)]
    muscles = spec.muscles
    if muscles is not None:
        s_c = scale_of(g0["c"], 0.1)
        blocks.append(("c", muscles.n_synergies, N + 1, s_c))
        if spec.strength_variables:
            blocks.append(("strength", len(spec.strength_variables), 1,
                           np.ones(len(spec.strength_variables))))
        if spec.assistive_torques:
            blocks.append(("assist", len(spec.assistive_torques), int(spec.assistive_nodes),
                           np.array(list(spec.assistive_torques.values()), dtype=float)))
    sizes = [r * c for _, r, c, _ in blocks] + [1 if free_time else 0]
    z = ca.MX.sym("z", int(sum(sizes)))
    V, offset = {}, 0
    for (key, rows, cols, sc), size in zip(blocks, sizes):
        V[key] = ca.diag(ca.DM(sc)) @ ca.reshape(z[offset:offset + size], rows, cols) \
            if rows else ca.MX(0, cols)
        offset += size
    T = z[offset] * s_T if free_time else ca.DM(spec.final_time)
    h = T / N
    q, u, a, tau, G, jerk = (V[k] for k in ("q", "u", "a", "tau", "G", "jerk"))
    c_syn = V.get("c")

    # ---- constraints (scaled); record which rows are which for reporting
    g, lbg, ubg, kinds = [], [], [], []

    def add(expr, kind, lo=0.0, hi=0.0):
        expr = ca.vec(expr)
        g.append(expr)
        lbg.append(np.full(expr.shape[0], lo))
        ubg.append(np.full(expr.shape[0], hi))
        kinds.append((kind, expr.shape[0]))

    q0, q1 = q[:, :-1], q[:, 1:]
    u0, u1 = u[:, :-1], u[:, 1:]
    a0, a1 = a[:, :-1], a[:, 1:]
    add(ca.diag(ca.DM(1 / s_q)) @ (q1 - (q0 + h * u0 + h ** 2 / 2 * a0 + h ** 3 / 6 * jerk)),
        "integration")
    add(ca.diag(ca.DM(1 / s_u)) @ (u1 - (u0 + h * a0 + h ** 2 / 2 * jerk)), "integration")
    add(ca.diag(ca.DM(1 / s_a)) @ (a1 - (a0 + h * jerk)), "integration")
    def target(values):
        """Targets at the nodes: by phase, or by time (periodic) in the verification."""
        if spec.target_period is None:
            return ca.DM(np.asarray(values).T)
        step = ca.SX.sym("h")
        f = ca.Function("target", [step], [_time_based_target(values, spec.target_period)(step)])
        return f(h)

    points = ca.DM(spec.load_points.T) if nb else ca.DM(0, N + 1)
    loads = []
    for k in range(nb):
        loads += [G[6 * k:6 * k + 3, :], points[3 * k:3 * k + 3, :], G[6 * k + 3:6 * k + 6, :]]
    L = ca.vertcat(*loads) if loads else ca.DM(0, N + 1)
    # the constraints are affine in the inverse-dynamics forces: build them on a free
    # symbol TAU standing for those forces, so their exact derivatives can be assembled
    # node by node (see below)
    foot_contact = spec.foot_contact
    n_out = nf + (6 * nb if foot_contact is not None else 0)
    TAU = ca.MX.sym("tau_id", n_out, N + 1)
    ri = model.residual_index
    add(TAU[ri, :], "residual")
    if na:
        add(ca.diag(ca.DM(1 / s_tau)) @ (TAU[model.actuated_index, :] - tau), "actuation")
    exclude = [model.index[c] for c in spec.periodic_exclude]
    keep = [i for i in range(nf) if i not in exclude]
    add(ca.diag(ca.DM(1 / s_q[keep])) @ (q[keep, -1] - q[keep, 0]), "periodicity")
    add(ca.diag(ca.DM(1 / s_u)) @ (u[:, -1] - u[:, 0]), "periodicity")
    if foot_contact is not None:
        # the ground reactions are the spring grids' (TAU's last rows); their periodicity
        # follows from that of q and u, so it is not imposed twice
        add(ca.diag(ca.DM(1 / s_G)) @ (TAU[nf:, :] - G), "contact")
    elif nb:
        add(ca.diag(ca.DM(1 / s_G)) @ (G[:, -1] - G[:, 0]), "periodicity")
    for cname, speed in spec.speed_goal.items():
        i = model.index[cname]
        add((q[i, -1] - q[i, 0] - speed * T) / s_q[i], "speed")
    if muscles is not None:
        # kinetic consistency: muscle moments = the joint torques (= inverse dynamics)
        rows = [model.actuated.index(cname) for cname in muscles.coordinates]
        muscle_function = muscles.casadi_function(model, spec.strength_variables)
        strength_args = (ca.repmat(V["strength"], 1, N + 1),) if spec.strength_variables else ()
        moments, activation = muscle_function.map(N + 1, "thread", 2)(q, u, c_syn,
                                                                     *strength_args)
        if spec.assistive_torques:
            # assistive torques (e.g. an exoskeleton) add to the muscle moments
            at_nodes = V["assist"] @ ca.DM(_periodic_interpolation(spec.phase,
                                                                   spec.assistive_nodes).T)
            names = list(spec.assistive_torques)
            moments = ca.vertcat(*[moments[k, :] + at_nodes[names.index(cname), :]
                                   if cname in names else moments[k, :]
                                   for k, cname in enumerate(muscles.coordinates)])
        add(ca.diag(ca.DM(1 / s_tau[rows])) @ (moments - tau[rows, :]), "kinetic")
        add(activation, "activation", 0.0, 1.0)

    # ---- cost
    cost = 0
    n_nodes = N + 1
    nodes = slice(0, n_nodes)
    if spec.coordinate_target is not None:
        e = ca.diag(ca.DM(1 / spec.coordinate_error)) @ (q - target(spec.coordinate_target))
        cost += ca.sumsqr(e[:, nodes]) / (nf * n_nodes)
    tracked = list(range(na)) if spec.torque_tracked is None else list(spec.torque_tracked)
    if spec.torque_target is not None and tracked:
        e = (tau[tracked, :] - target(np.asarray(spec.torque_target)[:, tracked])) \
            / spec.torque_error
        cost += ca.sumsqr(e[:, nodes]) / (len(tracked) * n_nodes)
    if muscles is not None and spec.synergy_target is not None:
        e = (c_syn - target(spec.synergy_target)) / spec.synergy_error
        cost += ca.sumsqr(e[:, nodes]) / (muscles.n_synergies * n_nodes)
    if muscles is not None and spec.activation_effort_error is not None:
        cost += ca.sumsqr(activation / spec.activation_effort_error) / (
            len(muscles.muscle_names) * n_nodes)
    if muscles is not None and spec.activation_target is not None:
        tracked_muscles = list(spec.activation_tracked)
        e = (activation[tracked_muscles, :] - target(spec.activation_target)) \
            / spec.activation_error
        cost += ca.sumsqr(e[:, nodes]) / (len(tracked_muscles) * n_nodes)
    metabolic_value = None
    if muscles is not None and spec.metabolic is not None:
        rate = _metabolic_rate_function(muscles, model, spec).map(N + 1, "thread", 2)(
            q, u, c_syn, *strength_args)
        metabolic_value = _metabolic_value(rate, h, T, q, model, spec.metabolic)
        cost += (metabolic_value / spec.metabolic["error"]) ** 2
    if spec.grf_target is not None and nb:
        e = ca.diag(ca.DM(1 / spec.grf_error)) @ (G - target(spec.grf_target))
        cost += ca.sumsqr(e[:, nodes]) / (6 * nb * n_nodes)
    cost += ca.sumsqr(ca.diag(ca.DM(1 / spec.jerk_error)) @ jerk) / (nf * N)
    if spec.extra_cost is not None:
        c_nodes = c_syn if c_syn is not None else ca.MX(0, N + 1)
        values = spec.extra_cost.map(N + 1, "serial")(q, u, a, tau, G, c_nodes)
        cost += spec.extra_cost_weight * ca.sum2(values) / n_nodes

    # ---- bounds on the scaled variables
    lbx, ubx, x0 = [], [], []
    for (key, rows, cols, sc), size in zip(blocks, sizes):
        if not rows:
            continue
        guess = np.asarray(g0[key], dtype=float).T / sc[:, None]
        lo = np.full((rows, cols), -np.inf)
        hi = np.full((rows, cols), np.inf)
        if key == "G" and foot_contact is None:
            for k in range(nb):
                off = ~spec.contact[:, k]
                lo[6 * k:6 * k + 6, off] = 0.0
                hi[6 * k:6 * k + 6, off] = 0.0
                lo[6 * k + 1, ~off] = 0.0           # the ground pushes, never pulls
            guess = np.clip(guess, lo, hi)
        if key == "c":
            lo[:, :] = 0.0                          # synergy activations are non-negative
            guess = np.clip(guess, lo, hi)
        if key == "strength":
            lo[:, 0], hi[:, 0] = spec.strength_bounds[:, 0], spec.strength_bounds[:, 1]
            guess = np.clip(guess, lo, hi)
        if key == "assist":
            lo[:, :], hi[:, :] = -1.0, 1.0          # |assistive torque| <= its bound
            guess = np.clip(guess, lo, hi)
        if key == "tau":
            for cname, (lower, upper) in spec.torque_limits.items():
                i = model.actuated.index(cname)
                lo[i, :], hi[i, :] = lower / sc[i], upper / sc[i]
            guess = np.clip(guess, lo, hi)
        if key == "q" and spec.coordinate_bounds is not None:
            lo[:, :] = (spec.coordinate_bounds[0] / sc)[:, None]
            hi[:, :] = (spec.coordinate_bounds[1] / sc)[:, None]
            guess = np.clip(guess, lo, hi)
        if key == "q":
            for cname, value in spec.fixed_start.items():
                i = model.index[cname]
                lo[i, 0] = hi[i, 0] = guess[i, 0] = value / sc[i]
        lbx.append(lo.T.ravel(order="C").reshape(-1))
        ubx.append(hi.T.ravel().reshape(-1))
        x0.append(guess.T.ravel())
    # CasADi reshape is column-major: column k (node k) is contiguous
    if free_time:
        lo_t, hi_t = spec.final_time_bounds
        lbx.append([lo_t / s_T])
        ubx.append([hi_t / s_T])
        x0.append([1.0])
    lbx, ubx, x0 = (np.concatenate(v) for v in (lbx, ubx, x0))
    gg = ca.vertcat(*g)
    lbg, ubg = np.concatenate(lbg), np.concatenate(ubg)
    nx, ng = z.shape[0], gg.shape[0]

    checkpoint = Checkpoint(results_dir, f"{name}_checkpoint") if results_dir else None
    meta = dict(problem=name, n_variables=int(nx), n_constraints=int(ng))
    if checkpoint is not None and resume:
        saved = checkpoint.load()
        if saved is not None and saved[1].get("n_variables") == nx and \
                saved[1].get("problem") == name:
            x0 = np.clip(saved[0]["x"], lbx, ubx)
            logger.info("%s: resuming from the checkpoint of iteration %s", name,
                        saved[1].get("iteration"))
    max_iter = int(spec.ipopt.get("max_iter", 500))
    bar = progress(total=max_iter, desc=f"{name} (IPOPT)") if show_progress else None
    monitor = _Monitor(nx, ng, checkpoint, max(1, int(checkpoint_every)), bar, meta)
    opts = {"ipopt.linear_solver": "mumps", "ipopt.print_level": 0, "print_time": False,
            "ipopt.sb": "yes", "ipopt.max_iter": max_iter, "ipopt.tol": 1e-6,
            "ipopt.constr_viol_tol": 1e-6, "ipopt.mu_strategy": "adaptive",
            "iteration_callback": monitor, "expand": bool(spec.ipopt.pop("expand", False))}
    for k, v in spec.ipopt.items():
        if k != "max_iter":
            opts[f"ipopt.{k}"] = v
    logger.info("%s: %d variables, %d constraints, %d mesh intervals", name, nx, ng, N)
    t0 = _time.perf_counter()
    if foot_contact is not None:
        tau_id = foot_contact._node.map(N + 1, "thread", 2)(q, u, a, points)
        node = (*foot_contact.node_derivatives(), ("q", "u", "a"), n_out)
    else:
        id_function = model.moving_point_dynamics() if spec.moving_points else \
            model.inverse_dynamics
        tau_id = id_function.map(N + 1, "thread", 2)(q, u, a, L)
        node = None
    opts.update(_derivative_functions(model, z, TAU, tau_id, cost, gg, blocks, sizes, points, N,
                                      spec.moving_points, node))
    g_real = ca.Function("g_affine_in_tau", [z, TAU], [gg])(z, tau_id)
    solver = ca.nlpsol(name, "ipopt", {"x": z, "f": cost, "g": g_real}, opts)
    build = _time.perf_counter() - t0
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    wall = _time.perf_counter() - t0
    if bar is not None:
        bar.close()
    stats = solver.stats()
    logger.debug("timings %s", {k: v for k, v in stats.items() if k.startswith("t_wall")})
    x = np.asarray(sol["x"]).ravel()
    gval = np.asarray(sol["g"]).ravel()
    # constraint violation in physical units for the residual rows, scaled elsewhere
    viol = np.maximum(0, np.maximum(lbg - gval, gval - ubg))
    report = dict(status=stats["return_status"], success=bool(stats["success"]),
                  iterations=int(stats["iter_count"]), objective=float(sol["f"]),
                  max_constraint_violation=float(viol.max()) if len(viol) else 0.0,
                  n_variables=int(nx), n_constraints=int(ng), mesh_intervals=N,
                  wall_time=wall, build_time=build)
    offset = 0
    for kind, count in kinds:
        key = f"max_violation_{kind}"
        report[key] = max(report.get(key, 0.0), float(viol[offset:offset + count].max()))
        offset += count
    logger.info("%s: IPOPT %s after %d iterations, %.1f s, max constraint violation %.2e",
                name, report["status"], report["iterations"], wall,
                report["max_constraint_violation"])
    if not report["success"]:
        if checkpoint is not None:
            checkpoint.save({"x": x}, dict(meta, iteration=monitor.iteration))
        raise SolverError(f"{name}: IPOPT did not converge ({report['status']}, "
                          f"{report['iterations']} iterations, max constraint violation "
                          f"{report['max_constraint_violation']:.2e}); the last iterate is "
                          "not a result" + (f" (checkpoint in {results_dir})" if results_dir
                                            else ""))
    if checkpoint is not None:
        checkpoint.clear()
    out, offset = {}, 0
    for (key, rows, cols, sc), size in zip(blocks, sizes):
        out[key] = (x[offset:offset + size].reshape(cols, rows) * sc[None, :]) if rows \
            else np.zeros((cols, 0))
        offset += size
    out["T"] = float(x[offset] * s_T) if free_time else spec.final_time
    if metabolic_value is not None:
        out["metabolic_cost"] = float(ca.Function("metabolic", [z], [metabolic_value])(x))
    out["points"] = np.asarray(spec.load_points, dtype=float)
    if spec.moving_points and nb:
        out["points"] = model.ground_points(out["q"], _loads(out["G"], out["points"], nb))
    if foot_contact is not None:
        out["tau_id"] = foot_contact.moments(out["q"], out["u"], out["a"])
    else:
        out["tau_id"] = model.moments(out["q"], out["u"], out["a"],
                                      _loads(out["G"], out["points"], nb))
    out["report"] = report
    return out


def _periodic_interpolation(phase, n_knots):
    """(n_nodes, n_knots) matrix: periodic piecewise-linear interpolation at ``phase``
    (in [0, 1]) of values at the knots j / n_knots, j = 0 .. n_knots - 1 (phase 1 = 0)."""
    n_knots = int(n_knots)
    x = (np.asarray(phase, dtype=float) % 1.0) * n_knots
    left = np.floor(x).astype(int) % n_knots
    frac = x - np.floor(x)
    B = np.zeros((len(x), n_knots))
    B[np.arange(len(x)), left] += 1 - frac
    B[np.arange(len(x)), (left + 1) % n_knots] += frac
    return B


def _derivative_functions(model, z, TAU, tau_id, cost, g, blocks, sizes, points, N,
                          moving_points=False, node=None):
    """Exact constraint Jacobian and Lagrangian Hessian for IPOPT, assembled per node.

    ``g(z, TAU)`` is affine in the inverse-dynamics forces TAU (nf x N+1) with constant
    coefficients C, so ``dg/dz = dg/dz|TAU + C blockdiag(d tau_k / d x_k) P`` and
    ``H = d2(f, g)/dz2|TAU + P^T blockdiag(d2 (w_k . tau_k) / d x_k^2) P`` with
    ``w = C^T lambda_g``; the per-node blocks come from SX Functions evaluated in a
    threaded map, far cheaper than differentiating the mapped forces through MX.
    ``node``: (jacobian, hessian, variable keys, number of outputs) of another node
    function (the modeled contact: inputs q, u, a; outputs tau and the foot reactions).
    """
    nf, nb = len(model.free), len(model.load_bodies)
    keys, n_out = ("q", "u", "a", "G"), nf
    if node is not None:
        jac, hess, keys, n_out = node
    else:
        jac, hess = model.node_derivatives(moving_points)
    offsets = dict(zip([b[0] for b in blocks], np.cumsum([0] + sizes[:-1])))
    rows = dict((b[0], b[1]) for b in blocks)
    scales = dict((b[0], b[3]) for b in blocks)
    index = []
    for k in range(N + 1):
        for key in keys:
            start = offsets[key] + k * rows[key]
            index += list(range(start, start + rows[key]))
    nd = sum(rows[key] for key in keys)
    nx = z.shape[0]
    P = ca.DM(ca.Sparsity.triplet(nd * (N + 1), nx, list(range(len(index))), index),
              np.ones(len(index)))
    D = np.concatenate([scales[key] for key in keys])
    X = ca.reshape(P @ z, nd, N + 1)
    D_rep = ca.repmat(ca.DM(D), 1, N + 1)
    pts = points if nb else ca.DM(0, N + 1)
    J_nodes = jac.map(N + 1, "thread", 2)(X, pts, D_rep)
    zero_tau = ca.DM.zeros(TAU.shape)
    C = ca.Function("C", [z, TAU], [ca.jacobian(g, ca.vec(TAU))])(ca.DM.zeros(nx), zero_tau)
    C = ca.sparsify(C)
    J_tau = ca.diagcat(*ca.horzsplit(J_nodes, nd)) @ P
    J = ca.Function("J", [z, TAU], [ca.jacobian(g, z)])(z, zero_tau) + C @ J_tau
    p = ca.MX.sym("p", 0)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.shape[0])
    W = ca.reshape(C.T @ lam_g, n_out, N + 1)
    H_nodes = hess.map(N + 1, "thread", 2)(X, pts, D_rep, W)
    H_rest = ca.Function("H", [z, TAU, lam_f, lam_g],
                         [ca.hessian(lam_f * cost + ca.dot(lam_g, g), z)[0]])(z, zero_tau,
                                                                              lam_f, lam_g)
    H = H_rest + P.T @ ca.diagcat(*ca.horzsplit(H_nodes, nd)) @ P
    g_val = ca.Function("g", [z, TAU], [g])(z, tau_id)
    jac_g = ca.Function("nlp_jac_g", [z, p], [g_val, J], ["x", "p"], ["g", "jac_g_x"])
    hess_lag = ca.Function("nlp_hess_l", [z, p, lam_f, lam_g], [ca.triu(H)],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    return {"jac_g": jac_g, "hess_lag": hess_lag}


def _loads(G, points, nb):
    """(n, 9 nb) inverse-dynamics loads from ground reactions (n, 6 nb) and points (n, 3 nb)."""
    blocks = []
    for k in range(nb):
        blocks += [G[:, 6 * k:6 * k + 3], points[:, 3 * k:3 * k + 3], G[:, 6 * k + 3:6 * k + 6]]
    return np.hstack(blocks) if blocks else np.zeros((len(G), 0))


def _split_loads(loads, nb):
    G = np.hstack([np.hstack([loads[:, 9 * k:9 * k + 3], loads[:, 9 * k + 6:9 * k + 9]])
                   for k in range(nb)]) if nb else np.zeros((len(loads), 0))
    P = np.hstack([loads[:, 9 * k + 3:9 * k + 6] for k in range(nb)]) if nb else \
        np.zeros((len(loads), 0))
    return G, P


# ----------------------------------------------------------------------------- tracking
DEFAULTS = dict(mesh_intervals=40, coordinate_error_deg=2.0, translation_error_m=0.01,
                moment_error=10.0, force_error=10.0, free_moment_error=5.0,
                jerk_error=1000.0, contact_threshold=10.0, max_iterations=500)


def _experimental(model: TorqueDrivenModel, data: GaitData, n_intervals, contact_threshold):
    """Experimental quantities at the nodes: q, u, a, jerk, ID moments, reactions, contact."""
    if data.coordinate_names != model.skeleton.coordinate_names:
        raise DataError("gait data coordinates are not the model's coordinates in order")
    if list(data.load_bodies) != list(model.load_bodies):
        raise DataError(f"gait data loads act on {data.load_bodies}, the model expects "
                        f"{model.load_bodies}")
    N = int(n_intervals)
    if N < 2:
        raise SettingsError(f"mesh_intervals must be at least 2, got {N}")
    t = data.time - data.time[0]
    T = data.duration
    phase = np.linspace(0.0, 1.0, N + 1)
    tn = phase * T
    qf = model.free_from_full(data.coordinates)
    _, ud, ad = _derivatives(t, qf)
    q = _resample(t, qf, tn)
    u = _resample(t, ud, tn)
    a = _resample(t, ad, tn)
    jerk = np.diff(a, axis=0) / (T / N)
    nb = len(model.load_bodies)
    loads = _resample(t, data.loads, tn, "linear") if nb else np.zeros((N + 1, 0))
    G, P = _split_loads(loads, nb)
    contact = np.column_stack([np.linalg.norm(G[:, 6 * k:6 * k + 3], axis=1) > contact_threshold
                               for k in range(nb)]) if nb else np.zeros((N + 1, 0), bool)
    G = G * np.repeat(contact, 6, axis=1)
    tau = model.moments(q, u, a, _loads(G, P, nb))
    return dict(phase=phase, T=T, q=q, u=u, a=a, jerk=jerk, tau=tau[:, model.actuated_index],
                G=G, P=P, contact=contact, tau_all=tau)


def _metrics(model, result_q, ref_q, G, ref_G, residuals, q_all, u_all, exclude, body_weight):
    rot = model.rotational
    err = result_q - ref_q
    rmse = np.sqrt(np.mean(err ** 2, axis=0))
    m = dict(coordinate_rmse_deg={c: float(np.degrees(r)) for c, r, k in
                                  zip(model.free, rmse, rot) if k},
             translation_rmse_m={c: float(r) for c, r, k in zip(model.free, rmse, rot) if not k})
    m["max_coordinate_rmse_deg"] = max(m["coordinate_rmse_deg"].values(), default=0.0)
    m["max_translation_rmse_m"] = max(m["translation_rmse_m"].values(), default=0.0)
    if G.shape[1]:
        forces = [i for i in range(G.shape[1]) if i % 6 < 3]
        grf_rmse = np.sqrt(np.mean((G - ref_G)[:, forces] ** 2, axis=0))
        m["ground_reaction_rmse_percent_bw"] = float(100 * grf_rmse.max() / body_weight)
    n_res = residuals.shape[1]
    rot_res = [i for i, c in enumerate(model.residual_index) if rot[c]]
    m["max_residual_moment"] = float(np.abs(residuals[:, rot_res]).max()) if rot_res else 0.0
    m["max_residual_force"] = float(np.abs(residuals[:, [i for i in range(n_res)
                                                         if i not in rot_res]]).max()) \
        if n_res > len(rot_res) else 0.0
    keep = [i for i in range(q_all.shape[1]) if i not in exclude]
    m["periodicity_error_q"] = float(np.abs(q_all[-1, keep] - q_all[0, keep]).max())
    m["periodicity_error_u"] = float(np.abs(u_all[-1] - u_all[0]).max())
    return m


def _result(kind, model, spec, sol, ref_q, ref_tau, ref_G, settings, exclude):
    body_weight = sum(b.mass for b in model.skeleton.bodies) * np.linalg.norm(model.skeleton.gravity)
    tau_id = sol["tau_id"]
    time = spec.phase * sol["T"]
    residuals = tau_id[:, model.residual_index]
    metrics = _metrics(model, sol["q"], ref_q, sol["G"], ref_G, residuals, sol["q"], sol["u"],
                       exclude, body_weight)
    metrics["final_time"] = sol["T"]
    return TrackingResult(kind, model.skeleton.path, list(model.free), list(model.actuated),
                          list(model.residual), list(model.load_bodies), time, sol["q"], sol["u"],
                          sol["a"], sol["jerk"], sol["tau"], residuals, sol["G"],
                          sol["points"], ref_q, ref_tau, ref_G, sol["report"], metrics,
                          settings)


def track(model, data: GaitData, *, mesh_intervals=DEFAULTS["mesh_intervals"],
          coordinate_error_deg=DEFAULTS["coordinate_error_deg"],
          translation_error_m=DEFAULTS["translation_error_m"],
          moment_error=DEFAULTS["moment_error"], force_error=DEFAULTS["force_error"],
          free_moment_error=DEFAULTS["free_moment_error"], jerk_error=DEFAULTS["jerk_error"],
          contact_threshold=DEFAULTS["contact_threshold"],
          max_iterations=DEFAULTS["max_iterations"], ipopt=None, results_dir=None,
          resume=True, show_progress=True, muscles=None, synergy_activations=None,
          synergy_activation_error=0.2, contact=None, activation_target=None,
          activation_error=0.1, metabolic_cost=None, extra_cost=None,
          extra_cost_weight=1.0) -> TrackingResult:
    """Torque-driven tracking of a gait cycle (see the module docstring for the problem).

    Modeled foot contact with ``contact`` (:class:`ContactModel`, or a list of GCP results
    or GCP results folders, one per loaded body): the ground reactions are no longer
    controls but the spring grids' forces at the optimized kinematics; each foot's total
    force and its moment about the measured point of application are tracked (allowable
    errors ``force_error``, ``free_moment_error``); no contact threshold applies, and the
    periodicity of the reactions follows from that of q and u (reported in
    ``metrics["periodicity_error_ground_reactions"]``, N / N m).

    Synergy-driven with ``muscles`` (:class:`MuscleActuation`): the synergy activations
    are controls (non-negative, activations within [0, 1]) and the torques of
    ``muscles.coordinates`` must equal the muscle moments at every node; the other
    coordinates stay torque-driven. ``synergy_activations`` (DataFrame indexed by time, or
    an array on ``data.time``; e.g. the NCP result) are tracked with allowable error
    ``synergy_activation_error`` and are the initial guess; returns a
    :class:`SynergyTrackingResult`.

    Allowable errors: ``coordinate_error_deg`` (deg), ``translation_error_m`` (m),
    ``moment_error`` (N m, joint moments vs inverse dynamics of the data), ``force_error``
    (N) and ``free_moment_error`` (N m) for the ground reactions, ``jerk_error``
    (rad/s^3 or m/s^3). Raises SolverError when IPOPT does not converge.

    Optional cost terms (the same in :func:`design`; :func:`_cost_options`):

    - ``activation_target`` (synergy-driven): muscle activations to track, a DataFrame
      indexed by time with muscle-name columns (any subset; an unknown name is a
      ModelError) or an array (frames of ``data.time``, every muscle); adds
      ``mean((a - a_target) / activation_error)^2`` over the tracked muscles and nodes
      (``activation_error`` dimensionless, default 0.1); e.g. EMG-derived or MTP/NCP
      activations. ``metrics["activation_rmse"]`` per tracked muscle.
    - ``metabolic_cost`` (synergy-driven): ``dict(model="B04" | "U03" | "U10", error=e,
      per="distance" | "time", body_mass=kg, specific_tension=Pa)``; adds ``(E / e)^2``
      where E is the muscles' smooth metabolic energy over the cycle (trapezoidal rule on
      the nodes of :func:`muscle_metabolic_rate`, activation = excitation; basal rate
      excluded) per body mass and per distance travelled by the root's forward
      translation (J/kg/m, default) or per cycle duration (W/kg); ``error`` in those
      units. ``body_mass`` defaults to the model's, ``specific_tension`` to
      :data:`nmsm.metabolics.SPECIFIC_TENSION`. ``metrics["metabolic_cost"]`` holds E.
    - ``extra_cost``: a user-supplied term, a callable ``f(q, u, a, tau, G, c)`` of one
      node's variables (CasADi SX column vectors: free coordinates (nf), speeds (nf),
      accelerations (nf), actuated joint torques (na, N m), ground reactions (6 per loaded
      body: force N, free moment N m, in ground) and synergy activations (n_synergies;
      size 0 when torque-driven)) returning a scalar CasADi expression, or a
      ``casadi.Function`` with those six inputs; its mean over the nodes times
      ``extra_cost_weight`` is added. Anything but a scalar output is a SettingsError.
    """
    model = model if isinstance(model, TorqueDrivenModel) else \
        TorqueDrivenModel(model, data.load_bodies)
    settings = dict(mesh_intervals=mesh_intervals, coordinate_error_deg=coordinate_error_deg,
                    translation_error_m=translation_error_m, moment_error=moment_error,
                    force_error=force_error, free_moment_error=free_moment_error,
                    jerk_error=jerk_error, contact_threshold=contact_threshold,
                    max_iterations=max_iterations)
    for key in ("coordinate_error_deg", "translation_error_m", "moment_error", "force_error",
                "free_moment_error", "jerk_error"):
        if not settings[key] > 0:
            raise SettingsError(f"allowable error '{key}' must be positive, got {settings[key]}")
    exp = _experimental(model, data, mesh_intervals, contact_threshold)
    nb = len(model.load_bodies)
    q_err = np.where(model.rotational, np.radians(coordinate_error_deg), translation_error_m)
    forward = model.forward_translation()
    guess_G = exp["G"]
    if contact is not None:
        contact = _as_contact_model(model, contact)
        guess_G = contact.reactions(exp["q"], exp["u"], exp["P"])
        settings.update(contact=[f.source for f in contact.feet],
                        contact_elements=contact.n_elements)
    spec = _Spec(int(mesh_intervals), exp["phase"], exp["T"], None, exp["P"], exp["contact"],
                 dict(q=exp["q"], u=exp["u"], a=exp["a"], tau=exp["tau"], G=guess_G,
                      jerk=exp["jerk"]),
                 exp["q"], q_err, exp["tau"], float(moment_error), exp["G"],
                 np.tile(np.r_[[force_error] * 3, [free_moment_error] * 3], nb),
                 np.full(len(model.free), float(jerk_error)),
                 [forward] if forward else [], dict(ipopt or {}, max_iter=int(max_iterations)),
                 foot_contact=contact)
    if muscles is not None:
        if not synergy_activation_error > 0:
            raise SettingsError("allowable error 'synergy_activation_error' must be positive, "
                                f"got {synergy_activation_error}")
        muscles.check(model)
        target = None if synergy_activations is None else \
            _synergy_nodes(synergy_activations, data, exp["phase"], muscles.n_synergies)
        guess_c = target if target is not None else np.full((len(exp["phase"]),
                                                             muscles.n_synergies), 0.05)
        spec = _Spec(**{**spec.__dict__, "muscles": muscles, "synergy_target": target,
                        "synergy_error": float(synergy_activation_error),
                        "guess": dict(spec.guess, c=guess_c)})
        settings.update(synergy_activation_error=synergy_activation_error)
    spec, cost_settings = _cost_options(spec, model, data, exp["phase"], muscles,
                                        activation_target, activation_error, metabolic_cost,
                                        extra_cost, extra_cost_weight)
    settings.update(cost_settings)
    sol = _solve(model, spec, "tracking", results_dir, resume=resume, show_progress=show_progress)
    exclude = [model.index[c] for c in spec.periodic_exclude]
    result = _result("tracking", model, spec, sol, exp["q"], exp["tau"], exp["G"], settings,
                     exclude)
    if muscles is not None:
        result = _synergy_result(result, model, muscles, sol, spec.synergy_target)
    _cost_metrics(result, sol, spec)
    result.metrics["experimental_max_residual"] = float(
        np.abs(exp["tau_all"][:, model.residual_index]).max())
    if contact is not None:
        _contact_metrics(result, contact, exp)
    if results_dir is not None:
        result.save(results_dir)
    return result


def _contact_metrics(result, contact: ContactModel, exp):
    """Metrics of a modeled-contact solution: periodicity of the modeled reactions (N,
    N m), force RMSE per foot (N) and, for comparison, the modeled reactions' force RMSE
    at the experimental kinematics (N)."""
    G, ref = result.ground_reactions, result.reference_ground_reactions
    nb = len(contact.feet)
    forces = [i for i in range(6 * nb) if i % 6 < 3]
    m = result.metrics
    # forces, and moments about the loaded bodies' origins (the measured points of the
    # first and last node differ, and the forward translation is not periodic)
    loads = contact.loads(result.coordinates[[0, -1]], result.speeds[[0, -1]])
    body_forces = [i for i in range(loads.shape[1]) if i % 9 < 3]
    body_moments = [i for i in range(loads.shape[1]) if i % 9 >= 6]
    m["periodicity_error_ground_reactions"] = [
        float(np.abs(G[-1, forces] - G[0, forces]).max()),
        float(np.abs(loads[1, body_moments] - loads[0, body_moments]).max())]
    m["periodicity_error_body_forces"] = float(np.abs(loads[1, body_forces]
                                                      - loads[0, body_forces]).max())
    m["ground_reaction_force_rmse"] = {
        body: np.sqrt(np.mean((G - ref)[:, 6 * k:6 * k + 3] ** 2, axis=0)).tolist()
        for k, body in enumerate(result.load_bodies)}
    at_exp = contact.reactions(exp["q"], exp["u"], exp["P"])
    m["experimental_kinematics_force_rmse"] = {
        body: np.sqrt(np.mean((at_exp - ref)[:, 6 * k:6 * k + 3] ** 2, axis=0)).tolist()
        for k, body in enumerate(result.load_bodies)}


def _synergy_nodes(values, data: GaitData, phase, n_synergies):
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
    return np.clip(_resample(t, v, tn, "linear"), 0.0, None)


def _activation_nodes(values, data: GaitData, phase, muscles: MuscleActuation):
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
    return tracked, _resample(t, v, tn, "linear")


#: Metabolic models of the ``metabolic_cost`` term (smooth forms of :mod:`nmsm.metabolics`).
METABOLIC_MODELS = ("B04", "U03", "U10")


def _metabolic_settings(metabolic_cost, model: "TorqueDrivenModel", muscles: MuscleActuation):
    """Validated ``metabolic_cost`` settings: model, error, per, body_mass (kg),
    specific_tension (Pa) and the :class:`nmsm.metabolics.MetabolicParameters`."""
    from . import metabolics

    d = dict(metabolic_cost)
    unknown = [k for k in d if k not in ("model", "error", "body_mass", "per",
                                         "specific_tension")]
    if unknown:
        raise SettingsError(f"metabolic_cost: unknown key(s) {unknown} (keys: model, error, "
                            "body_mass, per, specific_tension)")
    if muscles.pennation != "constant_angle":
        raise SettingsError("metabolic_cost: the fibre state assumes a constant pennation "
                            f"angle, the muscles use '{muscles.pennation}'")
    name = d.get("model", "B04")
    if name not in METABOLIC_MODELS:
        raise SettingsError(f"metabolic_cost: unknown model '{name}' (use "
                            f"{', '.join(METABOLIC_MODELS)})")
    per = d.get("per", "distance")
    if per not in ("distance", "time"):
        raise SettingsError(f"metabolic_cost: 'per' must be 'distance' or 'time', got '{per}'")
    if per == "distance" and model.forward_translation() is None:
        raise SettingsError("metabolic_cost per distance needs a forward translation of the "
                            "root (use per='time')")
    error = d.get("error")
    if error is None or not float(error) > 0:
        raise SettingsError(f"metabolic_cost: the allowable 'error' must be positive "
                            f"(J/kg/m per distance, W/kg per time), got {error}")
    body_mass = d.get("body_mass")
    body_mass = float(sum(b.mass for b in model.skeleton.bodies)) if body_mass is None \
        else float(body_mass)
    if not body_mass > 0:
        raise SettingsError(f"metabolic_cost: body_mass must be positive (kg), got {body_mass}")
    tension = d.get("specific_tension", metabolics.SPECIFIC_TENSION)
    p = muscles.parameters
    parameters = metabolics.MetabolicParameters.from_muscles(
        p.names, p.max_isometric_force, p.optimal_fiber_length, p.max_contraction_velocity,
        specific_tension=tension)
    return dict(model=name, error=float(error), per=per, body_mass=body_mass,
                specific_tension=np.asarray(tension, dtype=float).tolist(),
                parameters=parameters)


def muscle_metabolic_rate(name, activation, muscle_tendon_length, muscle_tendon_velocity,
                          muscle_parameters, metabolic_parameters, strength=None):
    """Smooth metabolic energy rate (W) of each rigid-tendon muscle, activation =
    excitation (no activation dynamics, as in the reference pipeline's treatment
    optimization). Inputs: CasADi column vectors (n_muscles, 1) of one node, or NumPy
    arrays (frames, n_muscles) or (n_muscles,); lengths m, velocities m/s (positive =
    lengthening). ``name`` in
    :data:`METABOLIC_MODELS`. The fibre state is :func:`nmsm.metabolics.rigid_tendon_state`'s
    (constant pennation); a muscle whose maximum isometric force is scaled by ``strength``
    is taken as scaled in cross-section, so its mass, forces and rate all scale with it
    (0 = removed, no cost)."""
    from . import metabolics
    from . import muscle as hill

    p = muscle_parameters
    col = (lambda x: ca.DM(np.asarray(x, dtype=float))) if hill.is_casadi(
        activation, muscle_tendon_length, muscle_tendon_velocity) else \
        (lambda x: np.asarray(x, dtype=float))
    lopt, lts = col(p.optimal_fiber_length), col(p.tendon_slack_length)
    alpha, vmax = col(p.pennation_angle_at_optimal), col(p.max_contraction_velocity)
    f_max = col(p.max_isometric_force)
    cos_alpha = np.cos(np.asarray(p.pennation_angle_at_optimal, dtype=float))
    l_norm = (muscle_tendon_length - lts) / (col(cos_alpha) * lopt)
    fiber_velocity = muscle_tendon_velocity / col(cos_alpha)
    f_l = hill.active_force_length(l_norm)
    f_v = hill.force_velocity(fiber_velocity / (vmax * lopt))
    active = f_max * activation * f_l * f_v
    passive = f_max * hill.passive_force_length(l_norm)
    mp = metabolic_parameters
    constants = type("MetabolicConstants", (), {k: col(getattr(mp, k)) for k in (
        "max_isometric_force", "optimal_fiber_length", "max_contraction_velocity", "mass",
        "slow_twitch_fraction")})
    if name == "B04":
        rate = metabolics.bhargava2004_smooth(activation, activation, l_norm, fiber_velocity,
                                              active, passive, f_l, constants)
    else:
        rate = metabolics.umberger2010_smooth(activation, activation, l_norm, fiber_velocity,
                                              active, f_l, constants,
                                              include_negative_mechanical_work=name == "U03")
    return rate if strength is None else rate * strength


def result_metabolic_cost(result, muscles: MuscleActuation, model="B04", per="time",
                          body_mass=None, specific_tension=None, smooth=False,
                          components=False):
    """The muscles' metabolic energy of a synergy-driven solution per body mass and per
    cycle duration (W/kg, ``per="time"``) or per distance travelled by the root's forward
    translation (J/kg/m): the exact models of :mod:`nmsm.metabolics` (``smooth=True``: the
    smooth forms the ``metabolic_cost`` term uses) on the rigid-tendon fibre states of the
    solution's activations (= excitations), lengths and velocities, each muscle's rate
    scaled by its strength (``muscles.strength``; pass the design's muscles), trapezoidal
    rule on the nodes, basal rate excluded. ``body_mass`` defaults to the model's (kg).
    Returns a float, or with ``components=True`` (exact models) a dict of the total and
    of each heat-rate component and the mechanical work, in the same units."""
    from . import metabolics

    tm = TorqueDrivenModel(result.model, result.load_bodies)
    settings = _metabolic_settings(dict(model=model, error=1.0, per=per, body_mass=body_mass,
                                        **({} if specific_tension is None else
                                           {"specific_tension": specific_tension})),
                                   tm, muscles)
    cols = [result.coordinate_names.index(n) for n in muscles.surrogate.coordinate_names]
    lengths, _, velocities = muscles.surrogate.geometry(result.coordinates[:, cols],
                                                        result.speeds[:, cols])
    activation = np.clip(np.asarray(result.activations, dtype=float), 0.0, 1.0)
    params = settings["parameters"]
    if smooth and components:
        raise SettingsError("result_metabolic_cost: components are those of the exact models")
    if smooth:
        rates = {"total": muscle_metabolic_rate(model, activation, lengths, velocities,
                                                muscles.parameters, params)}
    else:
        state = metabolics.rigid_tendon_state(activation, activation, lengths, velocities,
                                              muscles.parameters)
        exact = metabolics.MODELS[model](state, params)
        rates = {"total": exact.per_muscle, **(exact.components if components else {})}
    if per == "distance":
        i = result.coordinate_names.index(tm.forward_translation())
        denominator = settings["body_mass"] * (result.coordinates[-1, i] - result.coordinates[0, i])
    else:
        denominator = settings["body_mass"] * result.final_time
    out = {k: float(metabolics.metabolic_cost(result.time, (v * muscles.strength_vector()).sum(
        axis=1)) / denominator) for k, v in rates.items()}
    return out if components else out["total"]


def _metabolic_rate_function(muscles: MuscleActuation, model, spec) -> ca.Function:
    """Function (q, u, c[, strength]) -> summed smooth metabolic rate (W) of the muscles."""
    nf = len(model.free)
    q, u, c = ca.SX.sym("q", nf), ca.SX.sym("u", nf), ca.SX.sym("c", muscles.n_synergies)
    cols = [model.index[n] for n in muscles.surrogate.coordinate_names]
    length, _, velocity = muscles.surrogate.casadi_functions()["geometry"](q[cols], u[cols])
    activation = ca.DM(muscles.synergy_weights.T) @ c
    scale = ca.SX(ca.DM(muscles.strength_vector()))
    inputs = [q, u, c]
    if spec.strength_variables:
        s = ca.SX.sym("strength", len(spec.strength_variables))
        for k, m in enumerate(spec.strength_variables):
            scale[muscles.muscle_names.index(m)] = s[k]
        inputs.append(s)
    m = spec.metabolic
    rate = muscle_metabolic_rate(m["model"], activation, ca.vec(length), ca.vec(velocity),
                                 muscles.parameters, m["parameters"], scale)
    return ca.Function("metabolic_rate", inputs, [ca.sum1(rate)])


def _metabolic_value(rate, h, T, q, model, metabolic):
    """Energy over the cycle (trapezoidal rule on the nodes, J) per body mass and per
    distance travelled (J/kg/m) or per duration (W/kg)."""
    energy = h * (ca.sum2(rate) - 0.5 * (rate[0] + rate[-1]))
    if metabolic["per"] == "distance":
        i = model.index[model.forward_translation()]
        return energy / (metabolic["body_mass"] * (q[i, -1] - q[i, 0]))
    return energy / (metabolic["body_mass"] * T)


def _extra_cost_function(extra_cost, model: "TorqueDrivenModel", n_synergies=0) -> ca.Function:
    """The user's cost term as a Function of one node's (q, u, a, tau, G, c) -> scalar."""
    nf, na, nb = len(model.free), len(model.actuated), len(model.load_bodies)
    shapes = [nf, nf, nf, na, 6 * nb, n_synergies]
    names = ["q", "u", "a", "tau", "G", "c"]
    if isinstance(extra_cost, ca.Function):
        if extra_cost.n_in() != 6 or extra_cost.n_out() != 1:
            raise SettingsError(f"extra_cost: a casadi.Function must take 6 inputs (q, u, a, "
                                f"tau, G, c) and return 1 output, not {extra_cost.n_in()} "
                                f"and {extra_cost.n_out()}")
        bad = [f"{n} {extra_cost.size_in(k)} (expected ({r}, 1))"
               for k, (n, r) in enumerate(zip(names, shapes))
               if extra_cost.numel_in(k) != r]
        if bad:
            raise SettingsError(f"extra_cost: input sizes {', '.join(bad)}")
        function = extra_cost
    elif callable(extra_cost):
        symbols = [ca.SX.sym(n, r) for n, r in zip(names, shapes)]
        try:
            value = extra_cost(*symbols)
        except Exception as exc:   # the user's code on CasADi symbols
            raise SettingsError(f"extra_cost failed on CasADi SX symbols q, u, a, tau, G, c "
                                f"(sizes {shapes}): {type(exc).__name__}: {exc}") from None
        try:
            value = ca.SX(value)
        except (TypeError, RuntimeError, NotImplementedError) as exc:  # CasADi's refusals
            raise SettingsError(f"extra_cost: the callable must return a CasADi scalar "
                                f"expression, got {type(value).__name__} ({exc})") from None
        function = ca.Function("extra_cost", symbols, [value], names, ["cost"])
    else:
        raise SettingsError("extra_cost must be a callable f(q, u, a, tau, G, c) or a "
                            f"casadi.Function, got {type(extra_cost).__name__}")
    if function.size_out(0) != (1, 1):
        raise SettingsError(f"extra_cost must return a scalar per node, got shape "
                            f"{function.size_out(0)}")
    return function


def _cost_options(spec, model, data, exp_phase, muscles, activation_target,
                  activation_error, metabolic_cost, extra_cost, extra_cost_weight):
    """A spec with the optional cost terms (activation tracking, metabolic cost,
    user-supplied term) and the settings to record."""
    fields, settings = {}, {}
    if (activation_target is not None or metabolic_cost is not None) and muscles is None:
        raise SettingsError("activation_target and metabolic_cost need muscles (a "
                            "synergy-driven problem)")
    if activation_target is not None:
        if not activation_error > 0:
            raise SettingsError("allowable error 'activation_error' must be positive, got "
                                f"{activation_error}")
        tracked, values = _activation_nodes(activation_target, data, exp_phase, muscles)
        fields.update(activation_target=values, activation_tracked=tracked,
                      activation_error=float(activation_error))
        settings.update(activation_error=float(activation_error),
                        activation_tracked=[muscles.muscle_names[i] for i in tracked])
    if metabolic_cost is not None:
        m = _metabolic_settings(metabolic_cost, model, muscles)
        fields["metabolic"] = m
        settings["metabolic_cost"] = {k: v for k, v in m.items() if k != "parameters"}
    if extra_cost is not None:
        if not (np.isfinite(extra_cost_weight) and extra_cost_weight > 0):
            raise SettingsError(f"extra_cost_weight must be positive, got {extra_cost_weight}")
        fields.update(extra_cost=_extra_cost_function(
            extra_cost, model, muscles.n_synergies if muscles is not None else 0),
            extra_cost_weight=float(extra_cost_weight))
        settings["extra_cost_weight"] = float(extra_cost_weight)
    return (_Spec(**{**spec.__dict__, **fields}) if fields else spec), settings


def _cost_metrics(result, sol, spec):
    """Metrics of the optional cost terms."""
    m = result.metrics
    if spec.metabolic is not None:
        m["metabolic_cost"] = sol["metabolic_cost"]
        m["metabolic_cost_units"] = "J/kg/m" if spec.metabolic["per"] == "distance" else "W/kg"
    if spec.activation_target is not None and hasattr(result, "activations"):
        e = result.activations[:, spec.activation_tracked] - spec.activation_target
        m["activation_rmse"] = np.sqrt(np.mean(e ** 2, axis=0)).tolist()
    return result


def _synergy_result(result: TrackingResult, model, muscles: MuscleActuation, sol,
                    target) -> SynergyTrackingResult:
    moments, activations = muscles.evaluate(model, sol["q"], sol["u"], sol["c"])
    rows = [model.actuated.index(c) for c in muscles.coordinates]
    out = SynergyTrackingResult(
        **result.__dict__, muscle_names=muscles.muscle_names,
        muscle_coordinates=list(muscles.coordinates),
        synergy_weights=muscles.synergy_weights.tolist(), synergy_activations=sol["c"],
        activations=activations, muscle_moments=moments,
        reference_synergy_activations=np.zeros((len(sol["c"]), 0)) if target is None
        else np.asarray(target, dtype=float))
    m = out.metrics
    m["max_activation"] = float(activations.max())
    m["min_activation"] = float(activations.min())
    m["max_muscle_moment_error"] = float(np.abs(moments - sol["tau_id"][:, [
        model.actuated_index[r] for r in rows]]).max())
    if target is not None:
        m["synergy_activation_rmse"] = np.sqrt(np.mean((sol["c"] - target) ** 2,
                                                       axis=0)).tolist()
    return out


def _check_synergy_result(result, model, muscles, needed_by: str, label: str):
    """``result`` must be a synergy-driven result with as many synergies as ``muscles``
    (checked against ``model``); DataError naming ``needed_by`` and ``label`` otherwise."""
    if not isinstance(result, SynergyTrackingResult):
        raise DataError(f"{needed_by} needs a synergy-driven {label} result")
    muscles.check(model)
    if muscles.n_synergies != result.synergy_activations.shape[1]:
        raise DataError(f"the {label} has {result.synergy_activations.shape[1]} "
                        f"synergies, the muscles {muscles.n_synergies}")


def _verification_synergy_error(model, tracking, muscles, synergy_activation_error):
    """Check a synergy-driven verification's inputs; its allowable synergy-activation
    error (default: the tracking's / 100)."""
    _check_synergy_result(tracking, model, muscles, "synergy-driven verification", "tracking")
    if synergy_activation_error is None:
        return tracking.settings["synergy_activation_error"] / 100
    return synergy_activation_error


# stage 1 of the verification weakly tracks its start (the experimental coordinates) with
# this allowable error (rad or m): without it the fixed-point stage leaves some coordinates
# (the foot angles) undetermined and IPOPT's first steps blow up from some starts
_VERIFICATION_START_COORDINATE_ERROR = 0.01


def verify(model, data: GaitData, tracking: TrackingResult, *, final_time_guess=1.05,
           final_time_bounds=(0.8, 1.2), control_error=None, jerk_error=None,
           max_iterations=DEFAULTS["max_iterations"], ipopt=None, results_dir=None,
           resume=True, show_progress=True, muscles=None,
           synergy_activation_error=None, contact=None, extra_cost=None,
           extra_cost_weight=1.0) -> TrackingResult:
    """Verification: track only the tracking solution's controls, free final time.

    ``extra_cost``, ``extra_cost_weight``: a user-supplied term as in :func:`track`, added
    in both stages (not with modeled contact).

    With modeled foot contact (``contact``: the tracking's :class:`ContactModel`, or its
    GCP results): :func:`_verify_with_contact` (springs give the reactions, no anchors).

    Synergy-driven (``muscles`` given, ``tracking`` a :class:`SynergyTrackingResult`): the
    controls tracked are the synergy activations (allowable ``synergy_activation_error``,
    default the tracking's / 100), the torques of the coordinates without muscles and the
    ground reactions; the muscle-actuated torques are not tracked, they follow from the
    synergy activations through the muscles. Both stages are then synergy-driven, the
    first starting from the tracked (e.g. NCP) synergy activations. The coordinates the
    muscles span are bounded by the box the surrogate was fitted on (widened to the
    tracking's motion; :func:`_muscle_coordinate_bounds`): IPOPT's early iterates
    otherwise wander into poses where the polynomial lengths and moment arms extrapolate
    (muscle forces of 10^4 N), and on the sample cycle neither stage converged (300
    iterations); with the bounds, which are inactive at the solution, both converge and
    reproduce the tracking (20 intervals: 0.005 deg, final time within 1e-6 %).

    The controls are tracked as functions of time (cubic splines through the tracking's
    nodes, evaluated at the node times of the current final time), so a final time other
    than the tracking's shows up as a control error. The ground reactions act at points
    fixed on the feet (where the tracking's reactions act, on their wrench axes at floor
    height), so the feet carry their loads as they move; with points fixed in the ground
    the foot angles (subtalar, ankle) barely change any control and are not determined.
    Loads that move with the body leave the motion undetermined up to a translation and a
    uniform velocity (the same forces act wherever and however fast the body goes), so the
    root translations start where the tracking's did and the mean forward speed is the
    tracking's (the speed goal of the reference's prediction problems). Controls: joint
    torques (allowable ``control_error`` N m, default the tracking's moment error / 100)
    and ground reactions (the tracking's allowable errors / 100); jerk is minimized with
    1000 x the tracking's allowable jerk (default), so that it only regularizes. Solved in
    two stages: first with the loads at the tracking's points in the ground (only the
    forward translation anchored at the start), from the experimental motion with final
    time ``final_time_guess`` x the tracking's, then with the loads on the feet (all
    anchors) from that solution; the final time may range over
    ``final_time_bounds`` x the tracking's. ``metrics`` report the differences from the
    tracking solution (coordinates, final time).

    Robustness: stage 1 also tracks its start, the experimental coordinates, with an
    allowable error of 0.01 rad or m (``_VERIFICATION_START_COORDINATE_ERROR``); stage 2,
    whose solution is the result, does not. Without it IPOPT's first steps in stage 1 blew
    up from some starts (20 intervals: final_time_guess 0.95 and 1.0 hit 150 iterations,
    1.02 was diverging after 89, 1.05 took 19); with it every start tried (0.95 to 1.1, 1e-6 noise)
    converges in 6-49 + 5 iterations to the same solution.
    """
    if contact is not None:  # modeled foot contact: reactions from the spring grids
        if extra_cost is not None:
            raise SettingsError("extra_cost is not available with modeled contact")
        kwargs = dict(locals())
        for key in ("extra_cost", "extra_cost_weight"):
            kwargs.pop(key)
        return _verify_with_contact(**kwargs)
    model = model if isinstance(model, TorqueDrivenModel) else \
        TorqueDrivenModel(model, data.load_bodies)
    s = tracking.settings
    N = int(s["mesh_intervals"])
    if tracking.coordinate_names != model.free:
        raise DataError("the tracking result was made with other free coordinates")
    exp = _experimental(model, data, N, s["contact_threshold"])
    nb = len(model.load_bodies)
    control_error = s["moment_error"] / 100 if control_error is None else control_error
    jerk_error = 1000 * s["jerk_error"] if jerk_error is None else jerk_error
    T = tracking.final_time
    forward = model.forward_translation()
    fixed_points_spec = _Spec(
        N, exp["phase"], T * final_time_guess,
        (T * final_time_bounds[0], T * final_time_bounds[1]), tracking.load_points,
        exp["contact"],
        dict(q=exp["q"], u=exp["u"] / final_time_guess, a=exp["a"] / final_time_guess ** 2,
             tau=exp["tau"], G=exp["G"], jerk=exp["jerk"] / final_time_guess ** 3),
        exp["q"], np.full(len(model.free), _VERIFICATION_START_COORDINATE_ERROR),
        tracking.torques, float(control_error), tracking.ground_reactions,
        np.tile(np.r_[[s["force_error"] / 100] * 3, [s["free_moment_error"] / 100] * 3], nb),
        np.full(len(model.free), float(jerk_error)),
        [forward] if forward else [], dict(ipopt or {}, max_iter=int(max_iterations)),
        target_period=T,
        fixed_start={forward: float(tracking.coordinates[0, model.index[forward]])}
        if forward else {})
    if muscles is not None:
        synergy_activation_error = _verification_synergy_error(model, tracking, muscles,
                                                               synergy_activation_error)
        synergy_fields = {"muscles": muscles, "synergy_target": tracking.synergy_activations,
                          "synergy_error": float(synergy_activation_error),
                          "torque_tracked": [i for i, c in enumerate(model.actuated)
                                             if c not in muscles.coordinates]}
        # the surrogate's polynomials extrapolate outside the poses they were fitted on:
        # keep the muscle-spanned coordinates within that box (without it neither stage
        # converges on the sample cycle)
        synergy_fields["coordinate_bounds"] = _muscle_coordinate_bounds(
            model, muscles, tracking.coordinates)
        fixed_points_spec = _Spec(**{**fixed_points_spec.__dict__, **synergy_fields,
                                     "guess": dict(fixed_points_spec.guess, c=(
                                         tracking.reference_synergy_activations
                                         if tracking.reference_synergy_activations.size
                                         else tracking.synergy_activations))})
    fixed_points_spec, cost_settings = _cost_options(
        fixed_points_spec, model, data, exp["phase"], muscles, None, None, None, extra_cost,
        extra_cost_weight)
    # stage 1: loads at the tracking's points in the ground, from the experimental motion
    first = _solve(model, fixed_points_spec, "verification_fixed_points", results_dir,
                   resume=resume, show_progress=show_progress)
    # stage 2: loads at points on the feet, from stage 1
    local_points, reactions = _foot_fixed_loads(model, tracking.coordinates,
                                                tracking.ground_reactions, tracking.load_points)
    guess_G = _foot_fixed_loads(model, first["q"], first["G"], tracking.load_points)[1]
    spec = _Spec(**{**fixed_points_spec.__dict__,
                    "final_time": first["T"], "load_points": local_points,
                    "guess": dict(q=first["q"], u=first["u"], a=first["a"], tau=first["tau"],
                                  G=guess_G, jerk=first["jerk"],
                                  **({"c": first["c"]} if muscles is not None else {})),
                    "grf_target": reactions, "moving_points": True,
                    "coordinate_target": None,
                    "fixed_start": {c: float(tracking.coordinates[0, model.index[c]])
                                    for c in model.root_translations()},
                    "speed_goal": {forward: float((tracking.coordinates[-1, model.index[forward]]
                                                   - tracking.coordinates[0, model.index[forward]])
                                                  / T)} if forward else {}})
    sol = _solve(model, spec, "verification", results_dir, resume=resume,
                 show_progress=show_progress)
    sol["report"]["stage_1"] = {k: first["report"][k] for k in
                                ("status", "iterations", "max_constraint_violation", "wall_time")}
    exclude = [model.index[c] for c in spec.periodic_exclude]
    # compare with the tracking solution; the forward translation relative to its start
    q_ref = tracking.coordinates.copy()
    settings = dict(final_time_guess=final_time_guess, final_time_bounds=list(final_time_bounds),
                    control_error=control_error, jerk_error=jerk_error,
                    max_iterations=max_iterations, mesh_intervals=N,
                    contact_threshold=s["contact_threshold"], **cost_settings)
    result = _result("verification", model, spec, sol, q_ref, tracking.torques,
                     reactions, settings, exclude)
    result.metrics["final_time_error_percent"] = float(100 * abs(sol["T"] - T) / T)
    result.metrics["tracking_final_time"] = T
    if muscles is not None:
        result.settings["synergy_activation_error"] = synergy_activation_error
        result = _synergy_result(result, model, muscles, sol, tracking.synergy_activations)
    if results_dir is not None:
        result.save(results_dir)
    return result


def _check_design_inputs(model, torque_limits, muscles, strength, strength_bounds,
                         activation_effort_error, assistive_torques):
    """SettingsError for torque limits on unknown coordinates or not (lower < upper), and
    for muscle-based design variables without muscles."""
    for name, limits in torque_limits.items():
        if name not in model.actuated:
            raise SettingsError(f"torque_limits: '{name}' is not an actuated coordinate "
                                f"(actuated: {', '.join(model.actuated)})")
        if len(limits) != 2 or not limits[0] < limits[1]:
            raise SettingsError(f"torque_limits['{name}'] must be (lower, upper) with "
                                f"lower < upper, got {limits}")
    if muscles is None and (strength or strength_bounds or activation_effort_error or
                            assistive_torques):
        raise SettingsError("strength, strength_bounds, activation_effort_error and "
                            "assistive_torques need muscles (a synergy-driven design)")


def design(model, data: GaitData, reference: TrackingResult, *, torque_limits=None,
           final_time_bounds=(0.8, 1.2), control_error=None, jerk_error=None,
           coordinate_error_deg=10.0, translation_error_m=0.05,
           max_iterations=DEFAULTS["max_iterations"], ipopt=None, results_dir=None,
           resume=True, show_progress=True, muscles=None, strength=None,
           strength_bounds=None, synergy_activation_error=None,
           activation_effort_error=None, assistive_torques=None,
           assistive_nodes=6, contact=None, activation_target=None, activation_error=0.1,
           metabolic_cost=None, extra_cost=None, extra_cost_weight=1.0) -> TrackingResult:
    """Design problem (treatment prediction): a changed actuator or muscle.

    With modeled foot contact (``contact``, as in :func:`verify`):
    :func:`_design_with_contact` (``reference`` a modeled-contact solution, torque- or
    synergy-driven; the keywords below apply except the optional cost terms
    activation_target, metabolic_cost and extra_cost).

    ``torque_limits``: {actuated coordinate: (lower, upper)} in N m, e.g. the capacity of
    a weakened muscle group. Every control (joint torques, ground reactions on the feet)
    changes as little as possible from ``reference`` (a tracking or verification
    solution), with the verification's constraints, anchors and mean forward speed, free
    final time, warm-started from the reference. The motion is loosely kept near the
    reference (allowable ``coordinate_error_deg``, ``translation_error_m``) and within the
    model's coordinate ranges widened to the reference's motion: light segments such as
    the arms otherwise swing freely, as ideal torques of a few N m move them anywhere.
    ``metrics`` compare with the reference.

    Synergy-driven (``muscles`` given, ``reference`` a :class:`SynergyTrackingResult`; the
    post-surgery prediction of the reference pipeline): the synergy vectors stay fixed and
    the synergy activations change as little as possible from the reference's (allowable
    ``synergy_activation_error``, default the tracking's / 10), as do the torques of the
    coordinates without muscles and the ground reactions; the muscle-actuated torques
    follow from the muscles (kinetic consistency), activations within [0, 1].
    ``strength``: {muscle: scale} of the maximum isometric force, fixed for the run
    (0 removes the muscle); ``strength_bounds``: {muscle: (lower, upper)} makes those
    muscles' scales optimization variables. ``activation_effort_error`` adds
    ``mean((a / e_a)^2)`` over muscles and nodes (an effort term; without it nothing
    rewards a strength change). ``assistive_torques``: {muscle-actuated coordinate:
    bound (N m)} adds a design-variable joint torque (e.g. an exoskeleton) to the muscle
    moments there, periodic piecewise linear over the cycle through ``assistive_nodes``
    equally spaced knots, within +-bound. Returns a :class:`SynergyTrackingResult` whose
    ``metrics["strength"]`` holds every muscle's scale (optimized ones included) and
    ``metrics["assistive_torques"]`` the assistive torques at the nodes (N m).

    ``activation_target``/``activation_error`` and ``metabolic_cost`` (synergy-driven),
    ``extra_cost``/``extra_cost_weight``: the optional cost terms of :func:`track`. With
    ``metabolic_cost`` the design trades the change of the controls against the muscles'
    metabolic cost per distance (at the reference's mean speed) or per time.
    """
    if contact is not None:  # modeled foot contact: reactions from the spring grids
        if activation_target is not None or metabolic_cost is not None or \
                extra_cost is not None:
            raise SettingsError("activation_target, metabolic_cost and extra_cost are not "
                                "available in a design with modeled contact")
        return _design_with_contact(
            model, data, reference, contact, torque_limits=dict(torque_limits or {}),
            final_time_bounds=final_time_bounds, control_error=control_error,
            jerk_error=jerk_error, coordinate_error_deg=coordinate_error_deg,
            translation_error_m=translation_error_m, max_iterations=max_iterations,
            ipopt=ipopt, results_dir=results_dir, resume=resume, show_progress=show_progress,
            muscles=muscles, strength=strength, strength_bounds=strength_bounds,
            synergy_activation_error=synergy_activation_error,
            activation_effort_error=activation_effort_error,
            assistive_torques=assistive_torques, assistive_nodes=assistive_nodes)
    model = model if isinstance(model, TorqueDrivenModel) else \
        TorqueDrivenModel(model, data.load_bodies)
    s = reference.settings
    torque_limits = dict(torque_limits or {})
    _check_design_inputs(model, torque_limits, muscles, strength, strength_bounds,
                         activation_effort_error, assistive_torques)
    N = int(s["mesh_intervals"])
    if reference.coordinate_names != model.free:
        raise DataError("the reference result was made with other free coordinates")
    exp = _experimental(model, data, N, s["contact_threshold"])
    tracking_settings = s if "moment_error" in s else DEFAULTS
    nb = len(model.load_bodies)
    control_error = tracking_settings["moment_error"] / 10 if control_error is None \
        else control_error
    jerk_error = 100 * tracking_settings["jerk_error"] if jerk_error is None else jerk_error
    T = reference.final_time
    forward = model.forward_translation()
    local_points, reactions = _foot_fixed_loads(model, reference.coordinates,
                                                reference.ground_reactions, reference.load_points)
    spec = _Spec(
        N, exp["phase"], T, (T * final_time_bounds[0], T * final_time_bounds[1]), local_points,
        exp["contact"],
        dict(q=reference.coordinates, u=reference.speeds, a=reference.accelerations,
             tau=reference.torques, G=reactions, jerk=reference.jerk),
        reference.coordinates,
        np.where(model.rotational, np.radians(coordinate_error_deg), translation_error_m),
        reference.torques, float(control_error), reactions,
        np.tile(np.r_[[tracking_settings["force_error"] / 10] * 3,
                      [tracking_settings["free_moment_error"] / 10] * 3], nb),
        np.full(len(model.free), float(jerk_error)),
        [forward] if forward else [], dict(ipopt or {}, max_iter=int(max_iterations)),
        target_period=T,
        fixed_start={c: float(reference.coordinates[0, model.index[c]])
                     for c in model.root_translations()},
        moving_points=True,
        speed_goal={forward: float((reference.coordinates[-1, model.index[forward]] -
                                    reference.coordinates[0, model.index[forward]]) / T)}
        if forward else {},
        torque_limits={k: (float(v[0]), float(v[1])) for k, v in torque_limits.items()},
        coordinate_bounds=_coordinate_bounds(model, reference.coordinates))
    muscle_settings = {}
    if muscles is not None:
        spec, muscles, muscle_settings = _synergy_design_spec(
            spec, model, reference, muscles, strength, strength_bounds,
            synergy_activation_error, activation_effort_error, assistive_torques,
            assistive_nodes)
    spec, cost_settings = _cost_options(spec, model, data, exp["phase"], muscles,
                                        activation_target, activation_error, metabolic_cost,
                                        extra_cost, extra_cost_weight)
    muscle_settings = {**muscle_settings, **cost_settings}
    sol = _solve(model, spec, "design", results_dir, resume=resume, show_progress=show_progress)
    exclude = [model.index[c] for c in spec.periodic_exclude]
    settings = dict(torque_limits={k: list(v) for k, v in spec.torque_limits.items()},
                    final_time_bounds=list(final_time_bounds), control_error=control_error,
                    jerk_error=jerk_error, max_iterations=max_iterations, mesh_intervals=N,
                    contact_threshold=s["contact_threshold"], **{
                        k: tracking_settings[k] for k in ("moment_error", "force_error",
                                                          "free_moment_error", "jerk_error")
                        if k != "jerk_error"}, **muscle_settings)
    result = _result("design", model, spec, sol, reference.coordinates, reference.torques,
                     reactions, settings, exclude)
    if muscles is not None:
        result = _synergy_design_result(result, model, spec, muscles, sol)
    _cost_metrics(result, sol, spec)
    result.metrics["reference_final_time"] = T
    result.metrics["final_time_change_percent"] = float(100 * (sol["T"] - T) / T)
    result.metrics.update(gait_measures(result))
    if results_dir is not None:
        result.save(results_dir)
    return result


def _synergy_design_spec(spec, model, reference, muscles, strength, strength_bounds,
                         synergy_activation_error, activation_effort_error,
                         assistive_torques=None, assistive_nodes=6):
    """The synergy-driven additions to a design spec: (spec, muscles with the fixed
    strength scales, settings to record)."""
    _check_synergy_result(reference, model, muscles, "a synergy-driven design", "reference")
    if list(reference.muscle_names) != muscles.muscle_names:
        raise DataError(f"the reference was solved with muscles {reference.muscle_names}, "
                        f"not {muscles.muscle_names}")
    muscles = muscles.with_strength(strength or {})
    bounds = dict(strength_bounds or {})
    for name, limits in bounds.items():
        if name not in muscles.muscle_names:
            raise SettingsError(f"strength_bounds: '{name}' is not a muscle "
                                f"(muscles: {', '.join(muscles.muscle_names)})")
        if len(limits) != 2 or not 0 <= limits[0] < limits[1]:
            raise SettingsError(f"strength_bounds['{name}'] must be (lower, upper) with "
                                f"0 <= lower < upper, got {limits}")
    if synergy_activation_error is None:   # a tracking's allowable error / 10
        base = reference.settings.get("synergy_activation_error", 0.2) \
            if reference.kind == "tracking" else 0.2
        synergy_activation_error = base / 10
    if not synergy_activation_error > 0:
        raise SettingsError("allowable error 'synergy_activation_error' must be positive, "
                            f"got {synergy_activation_error}")
    if activation_effort_error is not None and not activation_effort_error > 0:
        raise SettingsError("allowable error 'activation_effort_error' must be positive, "
                            f"got {activation_effort_error}")
    assist = {str(k): float(v) for k, v in dict(assistive_torques or {}).items()}
    for name, bound in assist.items():
        if name not in muscles.coordinates:
            raise SettingsError(f"assistive_torques: '{name}' is not a muscle-actuated "
                                f"coordinate ({', '.join(muscles.coordinates)})")
        if not bound > 0:
            raise SettingsError(f"assistive_torques['{name}']: the bound must be positive "
                                f"(N m), got {bound}")
    if assist and int(assistive_nodes) < 2:
        raise SettingsError(f"assistive_nodes must be at least 2, got {assistive_nodes}")
    variables = list(bounds)
    guess = np.array([[min(max(muscles.strength.get(m, 1.0), bounds[m][0]), bounds[m][1])
                       for m in variables]])
    spec = _Spec(**{**spec.__dict__, "muscles": muscles,
                    "synergy_target": reference.synergy_activations,
                    "synergy_error": float(synergy_activation_error),
                    "torque_tracked": [i for i, c in enumerate(model.actuated)
                                       if c not in muscles.coordinates],
                    "strength_variables": variables,
                    "strength_bounds": np.array([bounds[m] for m in variables],
                                                dtype=float).reshape(-1, 2),
                    "activation_effort_error": activation_effort_error,
                    "assistive_torques": assist, "assistive_nodes": int(assistive_nodes),
                    "coordinate_bounds": _muscle_coordinate_bounds(model, muscles,
                                                                   reference.coordinates),
                    "guess": dict(spec.guess, c=reference.synergy_activations,
                                  **({"strength": guess} if variables else {}),
                                  **({"assist": np.zeros((int(assistive_nodes), len(assist)))}
                                     if assist else {}))})
    settings = dict(strength=dict(muscles.strength),
                    strength_bounds={k: list(map(float, v)) for k, v in bounds.items()},
                    synergy_activation_error=float(synergy_activation_error),
                    activation_effort_error=activation_effort_error,
                    assistive_torques=assist, assistive_nodes=int(assistive_nodes))
    return spec, muscles, settings


def gait_measures(result: TrackingResult) -> dict:
    """Clinical measures of one predicted cycle: stride time (s), stride length (m, the
    forward translation's travel), mean speed (m/s), cadence (steps/min, two steps per
    stride) and each rotational coordinate's range of motion (deg)."""
    model = TorqueDrivenModel(result.model, result.load_bodies)
    T = result.final_time
    forward = model.forward_translation()
    length = float(abs(result.coordinates[-1, model.index[forward]] -
                       result.coordinates[0, model.index[forward]])) if forward else 0.0
    q = result.coordinates
    return dict(stride_time=T, stride_length=length, speed=length / T,
                cadence=120.0 / T,
                range_of_motion_deg={c: float(np.degrees(q[:, i].max() - q[:, i].min()))
                                     for i, c in enumerate(result.coordinate_names)
                                     if model.rotational[i]})


def _muscle_coordinate_bounds(model, muscles, coordinates, margin=0.05):
    """:func:`_coordinate_bounds`, the surrogate's coordinates further held within the
    box its polynomials were fitted on (``fit_info["_sampling"]``), widened to include
    ``coordinates``: outside it the polynomial lengths and moment arms extrapolate."""
    lo, hi = _coordinate_bounds(model, coordinates, margin)
    sampling = getattr(muscles.surrogate, "fit_info", {}).get("_sampling")
    if sampling:
        for k, name in enumerate(muscles.surrogate.coordinate_names):
            i = model.index[name]
            lo[i] = max(lo[i], min(sampling["low"][k], coordinates[:, i].min()))
            hi[i] = min(hi[i], max(sampling["high"][k], coordinates[:, i].max()))
    return lo, hi


def _coordinate_bounds(model, coordinates, margin=0.05):
    """Model coordinate ranges widened to include ``coordinates`` (n, nf) +- ``margin``;
    unbounded root translations."""
    sk = model.skeleton
    lo = np.array([sk.coordinates[sk._index[c]].range[0] for c in model.free], dtype=float)
    hi = np.array([sk.coordinates[sk._index[c]].range[1] for c in model.free], dtype=float)
    lo = np.minimum(lo, coordinates.min(axis=0) - margin)
    hi = np.maximum(hi, coordinates.max(axis=0) + margin)
    for c in model.root_translations():
        lo[model.index[c]], hi[model.index[c]] = -np.inf, np.inf
    return lo, hi


def _foot_fixed_loads(model, coordinates, reactions, points):
    """Ground reactions (n, 6 nb) at ``points`` (n, 3 nb, ground) re-expressed at points
    fixed on the loaded bodies in the pose ``coordinates`` (free coordinates): the point of the wrench axis nearest the measured
    point, moved along the axis to the measured point's height when the force is mostly
    vertical (the floor), and the moment about it (parallel to the force). Returns the
    points in the bodies' frames (n, 3 nb) and the reactions [force, moment] (n, 6 nb)."""
    G = np.array(reactions, dtype=float)
    P = np.asarray(points, dtype=float)
    q_full = model.full(coordinates)[0]
    frames = model.skeleton.body_transforms(q_full)
    local = np.zeros_like(P)
    for k, body in enumerate(model.load_bodies):
        F, M, p = G[:, 6 * k:6 * k + 3], G[:, 6 * k + 3:6 * k + 6], P[:, 3 * k:3 * k + 3]
        norm2 = np.sum(F ** 2, axis=1)
        loaded = norm2 > 1e-6
        c = p.copy()
        c[loaded] += np.cross(F[loaded], M[loaded]) / norm2[loaded, None]
        floor = loaded & (np.abs(F[:, 1]) > 0.5 * np.sqrt(norm2))
        c[floor] += ((p[floor, 1] - c[floor, 1]) / F[floor, 1])[:, None] * F[floor]
        G[:, 6 * k + 3:6 * k + 6] = M - np.cross(c - p, F)
        X = frames[:, model.skeleton.body_names.index(body)]
        local[:, 3 * k:3 * k + 3] = np.einsum("nji,nj->ni", X[:, :3, :3], c - X[:, :3, 3])
    return local, G


# ----------------------------------------------------------------------------- settings
_DATA_KEYS = """
model = ""                  # .osim (e.g. the personalized model)
coordinates_file = ""       # IK result of one gait cycle (.sto/.mot; degrees are converted)
ground_reactions_file = ""  # measured ground reactions (.sto/.mot)
external_loads_file = ""    # OpenSim ExternalLoads .xml: which body gets which force columns
"""

_MUSCLES_SECTION = """
[muscles]                   # synergy-driven muscles; torque-driven when both are unset
sample_synergies = 0        # 3 or 4: the sample subject's right leg (9 muscles, the NCP's synergies)
muscles_file = ""           # or a MuscleActuation saved with nmsm.ocp.MuscleActuation.save (.json)
"""

SETTINGS_TEMPLATE = """
# nmsm track (alias: nmsm tracking): tracking of one gait cycle by direct collocation,
# torque-driven or synergy-driven ([muscles]), optionally followed by the verification
# problem. Paths are relative to this file.
""" + _DATA_KEYS + """contact_results = []         # modeled foot contact: GCP results folders (nmsm gcp), one per loaded
                             # body in the order of the external loads, e.g. ["gcp_left", "gcp_right"];
                             # empty: the ground reactions are free controls tracking the measured ones
results_dir = "tracking_results"
verify = false              # also solve the verification problem (results in <results_dir>/verification)
resume = true               # continue from a checkpoint left by an interrupted run

[tracking]
mesh_intervals = 40
coordinate_error_deg = 2.0  # allowable errors: each cost term is divided by its own
translation_error_m = 0.01
moment_error = 10.0         # N m, joint moments vs inverse dynamics of the data
force_error = 10.0          # N, ground reaction forces
free_moment_error = 5.0     # N m, ground reaction free moments
jerk_error = 1000.0         # rad/s^3
contact_threshold = 10.0    # N; below it a foot's ground reactions are held at zero (not with contact_results)
max_iterations = 500
synergy_activations_file = ""  # synergy-driven: tracked synergy activations (.sto, one column per
                               # synergy in order; default with sample_synergies: the NCP's)
synergy_activation_error = 0.2
activations_file = ""       # synergy-driven: measured/estimated muscle activations to track
                            # (.sto/.mot by time, one column per tracked muscle); empty: none
activation_error = 0.1      # allowable activation error of that term
metabolic_model = ""        # synergy-driven: "B04", "U03" or "U10" adds the smooth metabolic
                            # cost (E / metabolic_error)^2 of the driven muscles; empty: none
metabolic_error = 1.0       # W/kg (metabolic_per = "time") or J/kg/m ("distance")
metabolic_per = "time"      # "time" (W/kg) or "distance" (J/kg/m; not on a treadmill cycle)

[verification]
final_time_guess = 1.05     # initial guess of the final time, x the tracking's
final_time_lower = 0.8      # bounds of the free final time, x the tracking's
final_time_upper = 1.2
max_iterations = 500
""" + _MUSCLES_SECTION

VERIFY_TEMPLATE = """
# nmsm verify: the verification problem of a tracking solution (track only its controls,
# free final time; it must reproduce the tracking). Paths are relative to this file.
""" + _DATA_KEYS + """tracking_results = "tracking_results"  # folder with the tracking's solution.json
contact_results = []         # modeled foot contact: GCP results folders, one per loaded body in the
                             # order of the external loads; empty: those the tracking used (its
                             # solution.json records them), or free ground reactions if it used none
results_dir = "verification_results"
resume = true

[verification]
final_time_guess = 1.05     # initial guess of the final time, x the tracking's
final_time_lower = 0.8      # bounds of the free final time, x the tracking's
final_time_upper = 1.2
synergy_activation_error = 0.0  # synergy-driven; 0: the tracking's / 100
max_iterations = 500
""" + _MUSCLES_SECTION

DESIGN_TEMPLATE = """
# nmsm design: predict the cycle after a treatment (a weakened or removed muscle, a
# limited joint torque), free final time, same mean speed, controls changing as little
# as possible from a reference solution (tracking or verification). Paths relative to this file.
""" + _DATA_KEYS + """reference_results = "tracking_results"  # folder with the reference's solution.json
contact_results = []         # modeled foot contact: GCP results folders, one per
                             # loaded body in the order of the external loads; empty: those the
                             # reference used, or free ground reactions if it used none
results_dir = "design_results"
resume = true

[design]
final_time_lower = 0.8      # bounds of the free final time, x the reference's
final_time_upper = 1.2
coordinate_error_deg = 10.0  # the motion is kept loosely near the reference's
translation_error_m = 0.05
synergy_activation_error = 0.0  # synergy-driven; 0: the tracking's / 10 (0.02 by default)
activation_effort_error = 0.0   # synergy-driven effort term mean((a / e)^2); 0: none
assistive_nodes = 6         # knots of the periodic piecewise-linear assistive torques
activations_file = ""       # synergy-driven: muscle activations to track (.sto by time); empty: none
activation_error = 0.1
metabolic_model = ""        # synergy-driven: "B04", "U03" or "U10" adds the smooth metabolic cost
metabolic_error = 1.0       # W/kg (metabolic_per = "time") or J/kg/m ("distance")
metabolic_per = "time"
max_iterations = 500

[design.torque_limits]      # actuated coordinate = [lower, upper] (N m), e.g. ankle_angle_r = [-60.0, 30.0]

[design.strength]           # muscle = scale of its maximum isometric force (0 removes it), e.g. iliacus_r = 0.5

[design.strength_bounds]    # muscle = [lower, upper]: its strength scale is optimized within these

[design.assistive_torques]  # muscle-actuated coordinate = bound (N m) of an optimized assistive torque
""" + _MUSCLES_SECTION

#: command-line phase -> its settings template (run by :func:`run_settings`)
TEMPLATES = {"tracking": SETTINGS_TEMPLATE, "track": SETTINGS_TEMPLATE,
             "verify": VERIFY_TEMPLATE, "design": DESIGN_TEMPLATE}


def load_result(folder) -> TrackingResult:
    """A saved result (:meth:`TrackingResult.save`), synergy-driven or not."""
    path = Path(folder) / "solution.json"
    if not path.is_file():
        raise DataError("no solution.json in this folder", path=path)
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON: {exc}", path=path) from None
    cls = SynergyTrackingResult if "muscle_names" in meta else TrackingResult
    return cls.load(folder)


def _settings_data(settings):
    from .settings import resolve_path

    model = resolve_path(settings, "model")
    coords = resolve_path(settings, "coordinates_file")
    grf = settings.get("ground_reactions_file")
    xml = settings.get("external_loads_file")
    grf = resolve_path(settings, "ground_reactions_file") if grf else None
    xml = resolve_path(settings, "external_loads_file") if xml else None
    data = load_gait_data(model, coords, grf, xml)
    return TorqueDrivenModel(model, data.load_bodies), data


def _settings_muscles(settings):
    """(MuscleActuation or None, sample synergy activations or None) from [muscles]."""
    from .settings import resolve_path

    m = settings.get("muscles", {})
    src = settings.get("_settings_path", "settings")
    n, path = int(m.get("sample_synergies", 0)), m.get("muscles_file", "")
    if n and path:
        raise SettingsError(f"{src}: [muscles] give sample_synergies or muscles_file, not both")
    if n:
        if n not in (3, 4):
            raise SettingsError(f"{src}: [muscles] sample_synergies must be 0, 3 or 4, got {n}")
        return sample_muscle_actuation(n)
    if path:
        return MuscleActuation.load(resolve_path(settings, "muscles.muscles_file")), None
    return None, None


def _contact_feet(folders, model: TorqueDrivenModel, src, key) -> ContactModel:
    """The :class:`ContactModel` of GCP results ``folders`` (absolute paths), one per loaded
    body of ``model`` in its order; errors name the settings file ``src`` and ``key``."""
    feet = []
    for folder in folders:
        try:
            feet.append(FootContact.from_folder(folder))
        except DataError as exc:
            raise DataError(f"{src}: setting '{key}': {exc}") from None
    bodies = list(model.load_bodies)
    hindfeet = [f.hindfoot_body for f in feet]
    for folder, body in zip(folders, hindfeet):
        if body not in bodies:
            raise SettingsError(f"{src}: setting '{key}': the GCP result {folder} is for the "
                                f"foot on '{body}', not a loaded body of the external loads "
                                f"({bodies})")
    if len(feet) != len(bodies):
        raise SettingsError(f"{src}: setting '{key}' gives {len(feet)} GCP results folders, "
                            f"the external loads act on {len(bodies)} bodies {bodies}: one "
                            "folder per loaded body, in that order")
    if hindfeet != bodies:
        raise SettingsError(f"{src}: setting '{key}': the GCP results are for {hindfeet}, "
                            f"they must follow the order of the external loads {bodies}")
    return ContactModel(model, feet)


def _settings_contact(settings, model: TorqueDrivenModel, recorded: TrackingResult = None,
                      recorded_key=None) -> ContactModel | None:
    """Modeled foot contact from the settings' ``contact_results`` (GCP results folders
    relative to the settings file), or, when that is empty, from the folders the
    ``recorded`` result (a tracking or reference read from ``recorded_key``) used; None:
    free ground reactions."""
    from .settings import resolve_path

    src = settings.get("_settings_path", "settings")
    values = settings.get("contact_results", [])
    if not all(isinstance(v, str) and v for v in values):
        raise SettingsError(f"{src}: setting 'contact_results' must be a list of folder "
                            f"names, got {values!r}")
    used = None if recorded is None else recorded.settings.get("contact_elements")
    where = None if recorded is None else \
        resolve_path(settings, recorded_key) / "solution.json"
    if values:
        folders = []
        for i, value in enumerate(values):
            folder = Path(value).expanduser()
            folder = folder if folder.is_absolute() else Path(src).parent / folder
            if not folder.is_dir():
                raise SettingsError(f"{src}: setting 'contact_results' entry {i + 1} = "
                                    f"'{value}': {folder} is not a folder")
            folders.append(folder.resolve())
        if recorded is not None and used is None:
            raise DataError(f"{src}: setting 'contact_results' asks for modeled foot contact, "
                            f"but the result of '{recorded_key}' ({where}) was solved with "
                            "free (tracked) ground reactions: leave 'contact_results' empty "
                            "or give a result solved with contact")
        return _contact_feet(folders, model, src, "contact_results")
    if used is None:
        return None
    folders = [Path(f) for f in recorded.settings.get("contact") or []]
    if not folders or not all((f / "personalization.json").is_file() for f in folders):
        raise SettingsError(f"{src}: the result of '{recorded_key}' ({where}) used modeled "
                            f"foot contact from {recorded.settings.get('contact')}, not found "
                            "as GCP results folders: give them in 'contact_results'")
    return _contact_feet(folders, model, where, "contact")


def _float_pairs(table, key, src):
    out = {}
    for name, value in table.items():
        if not (isinstance(value, list) and len(value) == 2 and
                all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise SettingsError(f"{src}: setting '{key}.{name}' must be [lower, upper], got "
                                f"{value!r}")
        out[name] = (float(value[0]), float(value[1]))
    return out


def run_settings(settings: dict, settings_path, phase="track") -> TrackingResult:
    """Run ``phase`` ("track"/"tracking", "verify" or "design") from a settings dict read
    with its template (:data:`TEMPLATES`); returns the result (tracking's for "track")."""
    from .settings import resolve_path

    if phase not in TEMPLATES:
        raise SettingsError(f"unknown optimal control phase '{phase}' (known: "
                            f"{', '.join(TEMPLATES)})")
    src = settings.get("_settings_path", str(settings_path))
    model, data = _settings_data(settings)
    muscles, sample_commands = _settings_muscles(settings)
    out = resolve_path(settings, "results_dir", must_exist=False)
    if phase in ("track", "tracking"):
        contact = _settings_contact(settings, model)
        t = settings["tracking"]
        synergy = {}
        if muscles is not None:
            commands = sample_commands
            if t["synergy_activations_file"]:
                commands = io.read_storage(resolve_path(settings,
                                                        "tracking.synergy_activations_file"))
            synergy = dict(muscles=muscles, synergy_activations=commands,
                           synergy_activation_error=t["synergy_activation_error"])
        result = track(model, data, mesh_intervals=int(t["mesh_intervals"]),
                       coordinate_error_deg=t["coordinate_error_deg"],
                       translation_error_m=t["translation_error_m"],
                       moment_error=t["moment_error"], force_error=t["force_error"],
                       free_moment_error=t["free_moment_error"], jerk_error=t["jerk_error"],
                       contact_threshold=t["contact_threshold"],
                       max_iterations=int(t["max_iterations"]), results_dir=out,
                       resume=settings["resume"], contact=contact, **synergy,
                       **_settings_cost_terms(settings, "tracking", muscles, src))
        _print_report("tracking", result)
        if settings["verify"]:
            v = settings["verification"]
            ver = verify(model, data, result, final_time_guess=v["final_time_guess"],
                         final_time_bounds=(v["final_time_lower"], v["final_time_upper"]),
                         max_iterations=int(v["max_iterations"]),
                         results_dir=out / "verification", resume=settings["resume"],
                         muscles=muscles, contact=contact)
            _print_report("verification", ver)
        return result
    if phase == "verify":
        v = settings["verification"]
        tracking = load_result(resolve_path(settings, "tracking_results"))
        contact = _settings_contact(settings, model, tracking, "tracking_results")
        result = verify(model, data, tracking, final_time_guess=v["final_time_guess"],
                        final_time_bounds=(v["final_time_lower"], v["final_time_upper"]),
                        max_iterations=int(v["max_iterations"]), results_dir=out,
                        resume=settings["resume"], muscles=muscles,
                        synergy_activation_error=v["synergy_activation_error"] or None,
                        contact=contact)
        _print_report("verification", result)
        return result
    d = settings["design"]
    reference = load_result(resolve_path(settings, "reference_results"))
    contact = _settings_contact(settings, model, reference, "reference_results")
    strength = _float_table(d["strength"], "design.strength", src)
    assist = _float_table(d["assistive_torques"], "design.assistive_torques", src, " (N m)")
    muscle_args = {}
    if muscles is not None:
        muscle_args = dict(muscles=muscles, strength=strength,
                           strength_bounds=_float_pairs(d["strength_bounds"],
                                                        "design.strength_bounds", src),
                           synergy_activation_error=d["synergy_activation_error"] or None,
                           activation_effort_error=d["activation_effort_error"] or None,
                           assistive_torques=assist, assistive_nodes=int(d["assistive_nodes"]))
    elif strength or d["strength_bounds"] or d["activation_effort_error"] or assist:
        raise SettingsError(f"{src}: [design] strength, strength_bounds, assistive_torques "
                            "and activation_effort_error need synergy-driven muscles "
                            "([muscles])")
    result = design(model, data, reference,
                    torque_limits=_float_pairs(d["torque_limits"], "design.torque_limits", src),
                    final_time_bounds=(d["final_time_lower"], d["final_time_upper"]),
                    coordinate_error_deg=d["coordinate_error_deg"],
                    translation_error_m=d["translation_error_m"],
                    max_iterations=int(d["max_iterations"]), results_dir=out,
                    resume=settings["resume"], contact=contact, **muscle_args,
                    **_settings_cost_terms(settings, "design", muscles, src))
    _print_report("design", result)
    m = result.metrics
    print(f"  stride time {m['stride_time']:.4f} s ({m['final_time_change_percent']:+.2f} %), "
          f"stride length {m['stride_length']:.4f} m, cadence {m['cadence']:.1f} steps/min")
    return result


def _float_table(table, key, src, unit="") -> dict:
    """A settings table {name: number} as floats, or SettingsError naming the entry."""
    out = {}
    for name, value in table.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise SettingsError(f"{src}: setting '{key}.{name}' must be a number{unit}, "
                                f"got {value!r}")
        out[name] = float(value)
    return out


def _settings_cost_terms(settings, section, muscles, src) -> dict:
    """The activation-tracking and metabolic-cost keywords of ``track``/``design`` from a
    settings section (synergy-driven only)."""
    from .settings import resolve_path

    t = settings[section]
    out = {}
    if not t["activations_file"] and not t["metabolic_model"]:
        return out
    if muscles is None:
        raise SettingsError(f"{src}: [{section}] activations_file and metabolic_model need "
                            "synergy-driven muscles ([muscles])")
    if t["activations_file"]:
        out["activation_target"] = io.read_storage(
            resolve_path(settings, f"{section}.activations_file"))
        out["activation_error"] = float(t["activation_error"])
    if t["metabolic_model"]:
        if t["metabolic_model"] not in METABOLIC_MODELS:
            raise SettingsError(f"{src}: setting '{section}.metabolic_model' must be one of "
                                f"{', '.join(METABOLIC_MODELS)}, got '{t['metabolic_model']}'")
        out["metabolic_cost"] = dict(model=t["metabolic_model"],
                                     error=float(t["metabolic_error"]),
                                     per=t["metabolic_per"])
    return out


def _print_report(name, result: TrackingResult):
    s, m = result.solver, result.metrics
    print(f"{name}: IPOPT {s['status']}, {s['iterations']} iterations, "
          f"max constraint violation {s['max_constraint_violation']:.2e}, {s['wall_time']:.1f} s")
    print(f"  max coordinate RMSE {m['max_coordinate_rmse_deg']:.3f} deg, translations "
          f"{100 * m['max_translation_rmse_m']:.3f} cm, pelvis residuals <= "
          f"{m['max_residual_force']:.2e} N / {m['max_residual_moment']:.2e} N m")


# ----------------------------------------------------------------------------- modeled contact: verification, design
def _as_contact_model(model: TorqueDrivenModel, contact) -> ContactModel:
    """A :class:`ContactModel` on ``model`` (built from GCP results or folders if needed)."""
    contact = contact if isinstance(contact, ContactModel) else ContactModel(model, contact)
    if contact.model is not model and contact.model.free != model.free:
        raise SettingsError("the contact model was built on other free coordinates")
    if [f.hindfoot_body for f in contact.feet] != list(model.load_bodies):
        raise SettingsError(f"the contact model's feet ({[f.hindfoot_body for f in contact.feet]}) "
                            f"are not the loaded bodies {model.load_bodies} in order")
    return contact


def _contact_start(model: TorqueDrivenModel, result: TrackingResult, contact, label: str):
    """(contact model, result settings, mesh intervals) for a verification or design with
    modeled contact that starts from ``result`` (checked against ``model`` and the contact)."""
    contact = _as_contact_model(model, contact)
    _check_contact_result(result, contact, label)
    if result.coordinate_names != model.free:
        raise DataError(f"the {label} result was made with other free coordinates")
    return contact, result.settings, int(result.settings["mesh_intervals"])


def _check_contact_result(result: TrackingResult, contact: ContactModel, what: str):
    """``result`` must come from a modeled-contact problem with as many elements."""
    n = result.settings.get("contact_elements")
    if n is None:
        raise DataError(f"the {what} was solved with free (tracked) ground reactions; "
                        "give a modeled-contact result (track(..., contact=...))")
    if int(n) != contact.n_elements:
        raise DataError(f"the {what} used {n} contact elements, this contact model has "
                        f"{contact.n_elements}")


def _floor_invariant_translations(model: TorqueDrivenModel, contact: ContactModel, q, u,
                                  step=1e-3) -> list:
    """Root translations that leave the modeled reactions unchanged (the floor is level and
    uniform: moving the whole body along it changes no element force, e.g. pelvis_tx and
    pelvis_tz). Checked numerically: a ``step`` (m) shift at the poses ``q`` (n, nf),
    speeds ``u``, changes each foot's force by less than 1e-9 of its magnitude."""
    points = np.zeros((len(q), 3 * len(contact.feet)))
    forces = [i for i in range(6 * len(contact.feet)) if i % 6 < 3]
    base = contact.reactions(q, u, points)[:, forces]
    scale = max(np.abs(base).max(), 1.0)
    out = []
    for name in model.root_translations():
        shifted = np.array(q, dtype=float)
        shifted[:, model.index[name]] += step
        if np.abs(contact.reactions(shifted, u, points)[:, forces] - base).max() < 1e-9 * scale:
            out.append(name)
    return out


def _verify_with_contact(model, data: GaitData, tracking: TrackingResult, contact, *,
                         final_time_guess=1.05, final_time_bounds=(0.8, 1.2),
                         control_error=None, jerk_error=None,
                         max_iterations=DEFAULTS["max_iterations"], ipopt=None,
                         results_dir=None, resume=True, show_progress=True, muscles=None,
                         synergy_activation_error=None, initial_guess=None,
                         same_mean_speed=True, two_stage=None) -> TrackingResult:
    """Verification with modeled foot contact (``verify(..., contact=...)``).

    The tracking (``track(..., contact=...)``) is reproduced from its controls alone: the
    joint torques (allowable ``control_error`` N m, default the tracking's moment error /
    100; synergy-driven: the synergy activations, allowable ``synergy_activation_error``,
    default the tracking's / 100, and the torques of the coordinates without muscles),
    tracked as functions of time (cubic splines through the tracking's nodes at the node
    times of the current final time). The ground reactions are the spring grids' forces,
    not controls, and are not tracked. Free final time within ``final_time_bounds`` x the
    tracking's, initial guess ``final_time_guess`` x the tracking's; the motion starts
    from ``initial_guess`` (free coordinates at the nodes, (N+1, nf); default the
    experimental motion) with speeds, accelerations and jerk of the guessed final time.

    No load points and no anchors are needed: the springs push only where and when a foot
    touches the floor and friction depends on the feet's velocity. Only the translations
    along the level floor that change no element force (found numerically; pelvis_tx and
    pelvis_tz on the sample) are an exact symmetry, so they start where the tracking's did.
    The tracking's mean forward speed is kept (``same_mean_speed``, as in the reference's
    prediction problems): without it the torques leave a near-continuum of periodic
    motions (feet held by friction) and the final time is not pinned.

    Local minima: with ``two_stage`` (default: torque-driven only) a torque-driven problem
    without the speed goal (all the tracking's joint torques tracked, muscle moments
    included) is solved first, then the problem itself from that solution. On the sample
    (mesh 20) this brings the torque-driven verification back from 0.95 x the final time
    (in one stage it ends in a poor local minimum); the synergy-driven one is reproduced in
    one stage from 1.05 x, where two stages end in a local minimum. The tracking solution
    is feasible here and matches every target, so its cost (the jerk term) bounds the
    optimum: when the first strategy converges above it by more than 1e-5 (solver
    tolerance), the other one (one or two stages) is tried and the lower-cost solution
    returned (``solver["attempts"]``; ``metrics["local_minimum"]`` flags a result still
    above the bound, with a logged warning). Jerk is minimized with 1000 x the tracking's
    allowable jerk (default ``jerk_error``).
    ``metrics``: differences from the tracking (coordinates, final time, reactions).
    Raises SolverError when IPOPT does not converge.
    """
    model = model if isinstance(model, TorqueDrivenModel) else \
        TorqueDrivenModel(model, data.load_bodies)
    contact, s, N = _contact_start(model, tracking, contact, "tracking")
    lo, hi = final_time_bounds
    if not 0 < lo <= final_time_guess <= hi:
        raise SettingsError(f"final_time_guess {final_time_guess} must lie within "
                            f"final_time_bounds {tuple(final_time_bounds)} (> 0)")
    exp = _experimental(model, data, N, s["contact_threshold"])
    nb = len(model.load_bodies)
    control_error = s["moment_error"] / 100 if control_error is None else control_error
    jerk_error = 1000 * s["jerk_error"] if jerk_error is None else jerk_error
    if not control_error > 0 or not jerk_error > 0:
        raise SettingsError(f"control_error ({control_error}) and jerk_error ({jerk_error}) "
                            "must be positive")
    T = tracking.final_time
    k = float(final_time_guess)
    if initial_guess is None:
        q0, u0, a0, j0 = exp["q"], exp["u"] / k, exp["a"] / k ** 2, exp["jerk"] / k ** 3
    else:
        q0 = np.asarray(initial_guess, dtype=float)
        if q0.shape != exp["q"].shape:
            raise DataError(f"initial_guess has shape {q0.shape}, the mesh needs "
                            f"{exp['q'].shape} (nodes x free coordinates)")
        _, u0, a0 = _derivatives(exp["phase"] * T * k, q0)
        j0 = np.diff(a0, axis=0) / (T * k / N)
    forward = model.forward_translation()
    invariant = _floor_invariant_translations(model, contact, tracking.coordinates,
                                              tracking.speeds)
    spec = _Spec(
        N, exp["phase"], T * k, (T * lo, T * hi), tracking.load_points, exp["contact"],
        dict(q=q0, u=u0, a=a0, tau=exp["tau"],
             G=contact.reactions(q0, u0, tracking.load_points), jerk=j0),
        None, np.zeros(0), tracking.torques, float(control_error), None,
        np.tile(np.r_[[s["force_error"]] * 3, [s["free_moment_error"]] * 3], nb),
        np.full(len(model.free), float(jerk_error)),
        [forward] if forward else [], dict(ipopt or {}, max_iter=int(max_iterations)),
        target_period=T,
        fixed_start={c: float(tracking.coordinates[0, model.index[c]]) for c in invariant},
        speed_goal={forward: float((tracking.coordinates[-1, model.index[forward]]
                                    - tracking.coordinates[0, model.index[forward]]) / T)}
        if forward and same_mean_speed else {},
        foot_contact=contact)
    if muscles is not None:
        synergy_activation_error = _verification_synergy_error(model, tracking, muscles,
                                                               synergy_activation_error)
        guess_c = tracking.reference_synergy_activations \
            if tracking.reference_synergy_activations.size else tracking.synergy_activations
        spec = _Spec(**{**spec.__dict__, "muscles": muscles,
                        "synergy_target": tracking.synergy_activations,
                        "synergy_error": float(synergy_activation_error),
                        "torque_tracked": [i for i, c in enumerate(model.actuated)
                                           if c not in muscles.coordinates],
                        "guess": dict(spec.guess, c=guess_c)})
    two_stage = muscles is None if two_stage is None else bool(two_stage)

    def attempt(stages, name):
        problem, first = spec, None
        if stages:
            # stage 1, torque-driven without the speed goal: all the tracking's joint
            # torques (muscle moments included) bring the motion near a periodic solution;
            # stage 2, the problem itself (mean speed, muscles), from there
            first = _solve(model, _Spec(**{**spec.__dict__, "speed_goal": {}, "muscles": None,
                                           "synergy_target": None, "torque_tracked": None}),
                           f"{name}_free_speed", results_dir, resume=resume,
                           show_progress=show_progress)
            problem = _Spec(**{**spec.__dict__, "final_time": first["T"], "guess": dict(
                {key: first[key] for key in ("q", "u", "a", "tau", "G", "jerk")},
                **({"c": spec.guess["c"]} if muscles is not None else {}))})
        sol = _solve(model, problem, name, results_dir, resume=resume,
                     show_progress=show_progress)
        if first is not None:
            sol["report"]["stage_1"] = {k: first["report"][k] for k in
                                        ("status", "iterations", "max_constraint_violation",
                                         "wall_time", "objective")}
            sol["report"]["stage_1"]["final_time"] = first["T"]
        return sol

    # the tracking solution satisfies every constraint of this problem and matches its
    # targets exactly, so its cost (the jerk term alone) bounds the optimum: a converged
    # solution above it is a local minimum, and the other strategy is tried
    bound = float(np.sum((tracking.jerk / jerk_error) ** 2) / (len(model.free) * N))
    # cost differences below this (an RMS of 0.3 % of an allowable error) are solver
    # tolerance; the local minima seen on the sample and the toy lie 1e-4 to 1 above
    slack = 1e-5
    strategies = [two_stage, not two_stage] if spec.speed_goal else [False]
    attempts, sol = [], None
    for k, stages in enumerate(strategies):
        try:
            candidate = attempt(stages, "verification" if k == 0 else "verification_retry")
        except SolverError as error:
            attempts.append(dict(two_stage=stages, error=str(error)))
            continue
        rep = candidate["report"]
        attempts.append(dict(two_stage=stages, objective=rep["objective"],
                             final_time=candidate["T"], iterations=rep["iterations"] +
                             rep.get("stage_1", {}).get("iterations", 0),
                             wall_time=rep["wall_time"] + rep.get("stage_1", {}).get(
                                 "wall_time", 0.0)))
        if sol is None or rep["objective"] < sol["report"]["objective"]:
            sol = candidate
        if rep["objective"] <= bound + slack:
            break
    if sol is None:
        raise SolverError("verification: IPOPT did not converge in any attempt: "
                          + "; ".join(a["error"] for a in attempts))
    sol["report"]["attempts"] = attempts
    sol["report"]["tracking_cost_bound"] = bound
    above = sol["report"]["objective"] > bound + slack
    if above:
        phase_logger("ocp", results_dir).warning(
            "verification: converged, but to a local minimum (cost %.3g above the %.3g of "
            "the tracking solution itself)", sol["report"]["objective"], bound)
    exclude = [model.index[c] for c in spec.periodic_exclude]
    settings = dict(final_time_guess=final_time_guess, final_time_bounds=list(final_time_bounds),
                    control_error=control_error, jerk_error=jerk_error,
                    max_iterations=max_iterations, mesh_intervals=N, two_stage=two_stage,
                    contact_threshold=s["contact_threshold"], contact=s.get("contact"),
                    contact_elements=contact.n_elements, fixed_start=list(invariant),
                    initial_guess="experimental" if initial_guess is None else "given",
                    same_mean_speed=bool(same_mean_speed),
                    **{key: s[key] for key in ("moment_error", "force_error",
                                               "free_moment_error") if key in s})
    result = _result("verification", model, spec, sol, tracking.coordinates, tracking.torques,
                     tracking.ground_reactions, settings, exclude)
    result.metrics["final_time_error_percent"] = float(100 * abs(sol["T"] - T) / T)
    result.metrics["tracking_final_time"] = T
    result.metrics["local_minimum"] = bool(above)
    _contact_metrics(result, contact, exp)
    # here the reference reactions are the tracking's: drop the IK-motion comparison
    result.metrics.pop("experimental_kinematics_force_rmse", None)
    if muscles is not None:
        result.settings["synergy_activation_error"] = synergy_activation_error
        result = _synergy_result(result, model, muscles, sol, tracking.synergy_activations)
    if results_dir is not None:
        result.save(results_dir)
    return result


def _design_with_contact(model, data: GaitData, reference: TrackingResult, contact, *,
                         torque_limits, final_time_bounds=(0.8, 1.2), control_error=None,
                         jerk_error=None, coordinate_error_deg=10.0, translation_error_m=0.05,
                         max_iterations=DEFAULTS["max_iterations"], ipopt=None,
                         results_dir=None, resume=True, show_progress=True, muscles=None,
                         strength=None, strength_bounds=None, synergy_activation_error=None,
                         activation_effort_error=None, assistive_torques=None,
                         assistive_nodes=6) -> TrackingResult:
    """Design with modeled foot contact (``design(..., contact=...)``).

    ``torque_limits``: {actuated coordinate: (lower, upper)} N m. The joint torques (the
    only controls; the ground reactions come from the spring grids) change as little as
    possible from ``reference`` (a modeled-contact tracking or verification; allowable
    ``control_error``, default the tracking's moment error / 10), as functions of time
    over the reference's cycle; the motion is loosely kept near the reference
    (``coordinate_error_deg``, ``translation_error_m``) and within the model's coordinate
    ranges widened to the reference's motion; same mean forward speed, free final time
    within ``final_time_bounds`` x the reference's, warm-started from the reference. The
    translations along the floor that change no contact force start where the reference's
    did. Jerk: 100 x the tracking's allowable jerk (default ``jerk_error``).

    Synergy-driven (``muscles`` given; the reference pipeline's post-surgery prediction
    with its personalized contact model): ``reference`` must be a modeled-contact
    :class:`SynergyTrackingResult` (``track(..., contact=..., muscles=...)``), else
    DataError. The synergy vectors stay fixed; the synergy activations (allowable
    ``synergy_activation_error``, default the tracking's / 10) and the torques of the
    coordinates without muscles change as little as possible from the reference's, both
    tracked as functions of normalized time (the phase of the cycle: a changed stride
    time is not penalized as a shift of the controls), as is the loose motion target; the
    muscle-actuated torques are the muscle moments (kinetic consistency), activations in
    [0, 1], pelvis residuals zero, periodicity, same mean forward speed, free final time,
    ground reactions from the springs (so contact phases and temporal symmetry may
    change). ``strength``, ``strength_bounds``, ``activation_effort_error``,
    ``assistive_torques`` and ``assistive_nodes`` as in :func:`design`; the coordinates the
    muscles span stay within the surrogate's fitted box. Returns a
    :class:`SynergyTrackingResult` with ``metrics["strength"]`` (and
    ``metrics["assistive_torques"]``). Raises SolverError when IPOPT does not converge.
    """
    model = model if isinstance(model, TorqueDrivenModel) else \
        TorqueDrivenModel(model, data.load_bodies)
    _check_design_inputs(model, torque_limits, muscles, strength, strength_bounds,
                         activation_effort_error, assistive_torques)
    contact, s, N = _contact_start(model, reference, contact, "reference")
    exp = _experimental(model, data, N, s["contact_threshold"])
    errors = {key: s.get(key, DEFAULTS[key]) for key in ("moment_error", "force_error",
                                                          "free_moment_error", "jerk_error")}
    control_error = errors["moment_error"] / 10 if control_error is None else control_error
    jerk_error = 100 * errors["jerk_error"] if jerk_error is None else jerk_error
    nb = len(model.load_bodies)
    T = reference.final_time
    forward = model.forward_translation()
    invariant = _floor_invariant_translations(model, contact, reference.coordinates,
                                              reference.speeds)
    spec = _Spec(
        N, exp["phase"], T, (T * final_time_bounds[0], T * final_time_bounds[1]),
        reference.load_points, exp["contact"],
        dict(q=reference.coordinates, u=reference.speeds, a=reference.accelerations,
             tau=reference.torques, G=reference.ground_reactions, jerk=reference.jerk),
        reference.coordinates,
        np.where(model.rotational, np.radians(coordinate_error_deg), translation_error_m),
        reference.torques, float(control_error), None,
        np.tile(np.r_[[errors["force_error"]] * 3, [errors["free_moment_error"]] * 3], nb),
        np.full(len(model.free), float(jerk_error)),
        [forward] if forward else [], dict(ipopt or {}, max_iter=int(max_iterations)),
        target_period=T,
        fixed_start={c: float(reference.coordinates[0, model.index[c]]) for c in invariant},
        speed_goal={forward: float((reference.coordinates[-1, model.index[forward]] -
                                    reference.coordinates[0, model.index[forward]]) / T)}
        if forward else {},
        torque_limits={key: (float(v[0]), float(v[1])) for key, v in torque_limits.items()},
        coordinate_bounds=_coordinate_bounds(model, reference.coordinates),
        foot_contact=contact)
    muscle_settings = {}
    if muscles is not None:
        spec, muscles, muscle_settings = _synergy_design_spec(
            spec, model, reference, muscles, strength, strength_bounds,
            synergy_activation_error, activation_effort_error, assistive_torques,
            assistive_nodes)
        spec.target_period = None        # targets by normalized time (phase)
    sol = _solve(model, spec, "design", results_dir, resume=resume, show_progress=show_progress)
    exclude = [model.index[c] for c in spec.periodic_exclude]
    settings = dict(torque_limits={key: list(v) for key, v in spec.torque_limits.items()},
                    final_time_bounds=list(final_time_bounds), control_error=control_error,
                    jerk_error=jerk_error, coordinate_error_deg=coordinate_error_deg,
                    translation_error_m=translation_error_m, max_iterations=max_iterations,
                    mesh_intervals=N, contact_threshold=s["contact_threshold"],
                    contact=s.get("contact"), contact_elements=contact.n_elements,
                    fixed_start=list(invariant),
                    **{key: errors[key] for key in ("moment_error", "force_error",
                                                    "free_moment_error")}, **muscle_settings)
    if muscles is not None:
        settings["targets"] = "normalized time"
    result = _result("design", model, spec, sol, reference.coordinates, reference.torques,
                     reference.ground_reactions, settings, exclude)
    if muscles is not None:
        result = _synergy_design_result(result, model, spec, muscles, sol)
    result.metrics["reference_final_time"] = T
    result.metrics["final_time_change_percent"] = float(100 * (sol["T"] - T) / T)
    _contact_metrics(result, contact, exp)
    result.metrics.pop("experimental_kinematics_force_rmse", None)
    result.metrics.update(gait_measures(result))
    if results_dir is not None:
        result.save(results_dir)
    return result


def _synergy_design_result(result: TrackingResult, model, spec, muscles: MuscleActuation,
                           sol) -> "SynergyTrackingResult":
    """The :class:`SynergyTrackingResult` of a synergy-driven design solution: the final
    strength scales (optimized ones included) in ``metrics["strength"]``, the assistive
    torques at the nodes (N m) in ``metrics["assistive_torques"]`` and the muscle moment
    error counting them."""
    optimized = dict(zip(spec.strength_variables, sol["strength"].ravel().tolist())) \
        if spec.strength_variables else {}
    final = MuscleActuation(list(muscles.coordinates), muscles.surrogate, muscles.parameters,
                            muscles.synergy_weights, muscles.pennation,
                            dict(muscles.strength, **optimized))
    result = _synergy_result(result, model, final, sol, spec.synergy_target)
    result.metrics["strength"] = dict(zip(final.muscle_names,
                                          final.strength_vector().tolist()))
    if spec.assistive_torques:
        B = _periodic_interpolation(spec.phase, spec.assistive_nodes)
        assist = {c: B @ sol["assist"][:, k] for k, c in enumerate(spec.assistive_torques)}
        result.metrics["assistive_torques"] = {c: v.tolist() for c, v in assist.items()}
        total = result.muscle_moments + np.column_stack(
            [assist.get(c, np.zeros(len(B))) for c in muscles.coordinates])
        ids = [model.actuated_index[model.actuated.index(c)] for c in muscles.coordinates]
        result.metrics["max_muscle_moment_error"] = float(
            np.abs(total - sol["tau_id"][:, ids]).max())
    return result
