"""The design problem (treatment prediction, :func:`design`; with modeled foot contact
:func:`design_with_contact`): a changed actuator or muscle, every control changing as
little as possible from a reference solution, free final time, the same mean speed. A
thin front end like :func:`nmsm.ocp.track`: validate, build a
:class:`~nmsm.ocp.problem.Problem` by keyword, solve, return a result. Units: SI, radians.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import DataError, SettingsError
from .contact import contact_metrics, contact_start, floor_invariant_translations
from .costs import cost_metrics, with_cost_terms
from .data import GaitData, experimental_targets
from .interventions import intervention_profiles, orthosis_moment
from .muscles import MuscleActuation, muscle_coordinate_bounds
from .problem import DEFAULTS, Problem
from .results import (SynergyTrackingResult, TrackingResult, check_synergy_result,
                      gait_measures, synergy_result, tracking_result)
from .torque_model import TorqueDrivenModel, coordinate_bounds, foot_fixed_loads
from .transcription import periodic_interpolation, solve_collocation


def _check_design_inputs(model, torque_limits, muscles, strength, strength_bounds,
                         activation_effort_error, assistive_torques, interventions=None):
    """SettingsError for torque limits on unknown coordinates or not (lower < upper), and
    for muscle-based design variables or interventions without muscles."""
    for name, limits in torque_limits.items():
        if name not in model.actuated:
            raise SettingsError(f"torque_limits: '{name}' is not an actuated coordinate "
                                f"(actuated: {', '.join(model.actuated)})")
        if len(limits) != 2 or not limits[0] < limits[1]:
            raise SettingsError(f"torque_limits['{name}'] must be (lower, upper) with "
                                f"lower < upper, got {limits}")
    if muscles is None and (strength or strength_bounds or activation_effort_error or
                            assistive_torques or any((interventions or {}).values())):
        raise SettingsError("strength, strength_bounds, activation_effort_error, "
                            "assistive_torques, exoskeleton_torque, orthosis and stimulation "
                            "need muscles (a synergy-driven design)")


def design(model, data: GaitData, reference: TrackingResult, *, torque_limits=None,
           final_time_bounds=(0.8, 1.2), control_error=None, jerk_error=None,
           coordinate_error_deg=10.0, translation_error_m=0.05,
           max_iterations=DEFAULTS["max_iterations"], ipopt=None, results_dir=None,
           resume=True, show_progress=True, muscles=None, strength=None,
           strength_bounds=None, synergy_activation_error=None,
           activation_effort_error=None, assistive_torques=None,
           assistive_nodes=6, contact=None, activation_target=None, activation_error=0.1,
           metabolic_cost=None, extra_cost=None, extra_cost_weight=1.0,
           exoskeleton_torque=None, orthosis=None, stimulation=None) -> TrackingResult:
    """Design problem (treatment prediction): a changed actuator or muscle.

    With modeled foot contact (``contact``, as in :func:`verify`):
    :func:`design_with_contact` (``reference`` a modeled-contact solution, torque- or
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

    Fixed interventions (synergy-driven; not design variables): ``exoskeleton_torque``
    {muscle-actuated coordinate: knot values (N m, in the coordinate's positive
    direction)}, a prescribed torque periodic piecewise linear through equally spaced knots
    over the cycle (phase 0 = the reference's start), added to the muscle moments;
    ``orthosis`` {muscle-actuated coordinate: (stiffness N m/rad, neutral angle rad)}, a
    passive moment ``-k (q - q0)`` added there; ``stimulation`` {muscle: (amplitude,
    [(start, end), ...])} an excitation added to the synergies' inside the windows
    (fractions of the cycle), activations still within [0, 1] (not with
    ``metabolic_cost``). ``metrics["intervention_moments"]`` holds each coordinate's
    exoskeleton plus orthosis moment at the nodes (N m).

    ``activation_target``/``activation_error`` and ``metabolic_cost`` (synergy-driven),
    ``extra_cost``/``extra_cost_weight``: the optional cost terms of :func:`track`. With
    ``metabolic_cost`` the design trades the change of the controls against the muscles'
    metabolic cost per distance (at the reference's mean speed) or per time.
    """
    interventions = dict(exoskeleton_torque=exoskeleton_torque, orthosis=orthosis,
                         stimulation=stimulation)
    if stimulation and metabolic_cost is not None:
        raise SettingsError("metabolic_cost is not available with stimulation (the "
                            "metabolic model sees the synergies' excitation only)")
    if contact is not None:  # modeled foot contact: reactions from the spring grids
        if activation_target is not None or metabolic_cost is not None or \
                extra_cost is not None:
            raise SettingsError("activation_target, metabolic_cost and extra_cost are not "
                                "available in a design with modeled contact")
        return design_with_contact(
            model, data, reference, contact, torque_limits=dict(torque_limits or {}),
            final_time_bounds=final_time_bounds, control_error=control_error,
            jerk_error=jerk_error, coordinate_error_deg=coordinate_error_deg,
            translation_error_m=translation_error_m, max_iterations=max_iterations,
            ipopt=ipopt, results_dir=results_dir, resume=resume, show_progress=show_progress,
            muscles=muscles, strength=strength, strength_bounds=strength_bounds,
            synergy_activation_error=synergy_activation_error,
            activation_effort_error=activation_effort_error,
            assistive_torques=assistive_torques, assistive_nodes=assistive_nodes,
            **interventions)
    model = model if isinstance(model, TorqueDrivenModel) else \
        TorqueDrivenModel(model, data.load_bodies)
    s = reference.settings
    torque_limits = dict(torque_limits or {})
    _check_design_inputs(model, torque_limits, muscles, strength, strength_bounds,
                         activation_effort_error, assistive_torques, interventions)
    N = int(s["mesh_intervals"])
    if reference.coordinate_names != model.free:
        raise DataError("the reference result was made with other free coordinates")
    exp = experimental_targets(model, data, N, s["contact_threshold"])
    tracking_settings = s if "moment_error" in s else DEFAULTS
    nb = len(model.load_bodies)
    control_error = tracking_settings["moment_error"] / 10 if control_error is None \
        else control_error
    jerk_error = 100 * tracking_settings["jerk_error"] if jerk_error is None else jerk_error
    T = reference.final_time
    forward = model.forward_translation()
    local_points, reactions = foot_fixed_loads(model, reference.coordinates,
                                               reference.ground_reactions, reference.load_points)
    spec = Problem(
        n_intervals=N, phase=exp["phase"], final_time=T,
        final_time_bounds=(T * final_time_bounds[0], T * final_time_bounds[1]),
        load_points=local_points, contact=exp["contact"],
        guess=dict(q=reference.coordinates, u=reference.speeds, a=reference.accelerations,
                   tau=reference.torques, G=reactions, jerk=reference.jerk),
        coordinate_target=reference.coordinates,
        coordinate_error=np.where(model.rotational, np.radians(coordinate_error_deg),
                                  translation_error_m),
        torque_target=reference.torques, torque_error=float(control_error),
        grf_target=reactions,
        grf_error=np.tile(np.r_[[tracking_settings["force_error"] / 10] * 3,
                                [tracking_settings["free_moment_error"] / 10] * 3], nb),
        jerk_error=np.full(len(model.free), float(jerk_error)),
        periodic_exclude=[forward] if forward else [],
        ipopt=dict(ipopt or {}, max_iter=int(max_iterations)),
        target_period=T,
        fixed_start={c: float(reference.coordinates[0, model.index[c]])
                     for c in model.root_translations()},
        moving_points=True,
        speed_goal={forward: float((reference.coordinates[-1, model.index[forward]] -
                                    reference.coordinates[0, model.index[forward]]) / T)}
        if forward else {},
        torque_limits={k: (float(v[0]), float(v[1])) for k, v in torque_limits.items()},
        coordinate_bounds=coordinate_bounds(model, reference.coordinates))
    muscle_settings = {}
    if muscles is not None:
        spec, muscles, muscle_settings = _synergy_design_spec(
            spec, model, reference, muscles, strength, strength_bounds,
            synergy_activation_error, activation_effort_error, assistive_torques,
            assistive_nodes, interventions)
    spec, cost_settings = with_cost_terms(spec, model, data, exp["phase"], muscles,
                                          activation_target, activation_error, metabolic_cost,
                                          extra_cost, extra_cost_weight)
    muscle_settings = {**muscle_settings, **cost_settings}
    sol = solve_collocation(model, spec, "design", results_dir, resume=resume,
                            show_progress=show_progress)
    exclude = [model.index[c] for c in spec.periodic_exclude]
    settings = dict(torque_limits={k: list(v) for k, v in spec.torque_limits.items()},
                    final_time_bounds=list(final_time_bounds), control_error=control_error,
                    jerk_error=jerk_error, max_iterations=max_iterations, mesh_intervals=N,
                    contact_threshold=s["contact_threshold"], **{
                        k: tracking_settings[k] for k in ("moment_error", "force_error",
                                                          "free_moment_error", "jerk_error")
                        if k != "jerk_error"}, **muscle_settings)
    result = tracking_result("design", model, spec, sol, reference.coordinates, reference.torques,
                             reactions, settings, exclude)
    if muscles is not None:
        result = synergy_design_result(result, model, spec, muscles, sol)
    cost_metrics(result, sol, spec)
    result.metrics["reference_final_time"] = T
    result.metrics["final_time_change_percent"] = float(100 * (sol["T"] - T) / T)
    result.metrics.update(gait_measures(result))
    if results_dir is not None:
        result.save(results_dir)
    return result


def _synergy_design_spec(spec, model, reference, muscles, strength, strength_bounds,
                         synergy_activation_error, activation_effort_error,
                         assistive_torques=None, assistive_nodes=6, interventions=None):
    """The synergy-driven additions to a design spec: (spec, muscles with the fixed
    strength scales, settings to record)."""
    check_synergy_result(reference, model, muscles, "a synergy-driven design", "reference")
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
    torques, springs, excitation, intervention_settings = intervention_profiles(
        muscles, spec.phase, **(interventions or {}))
    variables = list(bounds)
    guess = np.array([[min(max(muscles.strength.get(m, 1.0), bounds[m][0]), bounds[m][1])
                       for m in variables]])
    spec = replace(
        spec, muscles=muscles, synergy_target=reference.synergy_activations,
        synergy_error=float(synergy_activation_error),
        torque_tracked=[i for i, c in enumerate(model.actuated) if c not in muscles.coordinates],
        strength_variables=variables,
        strength_bounds=np.array([bounds[m] for m in variables], dtype=float).reshape(-1, 2),
        activation_effort_error=activation_effort_error,
        assistive_torques=assist, assistive_nodes=int(assistive_nodes),
        prescribed_torques=torques, orthoses=springs, added_excitation=excitation,
        coordinate_bounds=muscle_coordinate_bounds(model, muscles, reference.coordinates),
        guess=dict(spec.guess, c=reference.synergy_activations,
                   **({"strength": guess} if variables else {}),
                   **({"assist": np.zeros((int(assistive_nodes), len(assist)))}
                      if assist else {})))
    settings = dict(strength=dict(muscles.strength),
                    strength_bounds={k: list(map(float, v)) for k, v in bounds.items()},
                    synergy_activation_error=float(synergy_activation_error),
                    activation_effort_error=activation_effort_error,
                    assistive_torques=assist, assistive_nodes=int(assistive_nodes),
                    **intervention_settings)
    return spec, muscles, settings


def design_with_contact(model, data: GaitData, reference: TrackingResult, contact, *,
                        torque_limits, final_time_bounds=(0.8, 1.2), control_error=None,
                        jerk_error=None, coordinate_error_deg=10.0, translation_error_m=0.05,
                        max_iterations=DEFAULTS["max_iterations"], ipopt=None,
                        results_dir=None, resume=True, show_progress=True, muscles=None,
                        strength=None, strength_bounds=None, synergy_activation_error=None,
                        activation_effort_error=None, assistive_torques=None,
                        assistive_nodes=6, exoskeleton_torque=None, orthosis=None,
                        stimulation=None) -> TrackingResult:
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
    ``assistive_torques``, ``assistive_nodes``, ``exoskeleton_torque``, ``orthosis`` and
    ``stimulation`` as in :func:`design`; the coordinates the
    muscles span stay within the surrogate's fitted box. Returns a
    :class:`SynergyTrackingResult` with ``metrics["strength"]`` (and
    ``metrics["assistive_torques"]``). Raises SolverError when IPOPT does not converge.
    """
    interventions = dict(exoskeleton_torque=exoskeleton_torque, orthosis=orthosis,
                         stimulation=stimulation)
    model = model if isinstance(model, TorqueDrivenModel) else \
        TorqueDrivenModel(model, data.load_bodies)
    _check_design_inputs(model, torque_limits, muscles, strength, strength_bounds,
                         activation_effort_error, assistive_torques, interventions)
    contact, s, N = contact_start(model, reference, contact, "reference")
    exp = experimental_targets(model, data, N, s["contact_threshold"])
    errors = {key: s.get(key, DEFAULTS[key]) for key in ("moment_error", "force_error",
                                                          "free_moment_error", "jerk_error")}
    control_error = errors["moment_error"] / 10 if control_error is None else control_error
    jerk_error = 100 * errors["jerk_error"] if jerk_error is None else jerk_error
    nb = len(model.load_bodies)
    T = reference.final_time
    forward = model.forward_translation()
    invariant = floor_invariant_translations(model, contact, reference.coordinates,
                                             reference.speeds)
    spec = Problem(
        n_intervals=N, phase=exp["phase"], final_time=T,
        final_time_bounds=(T * final_time_bounds[0], T * final_time_bounds[1]),
        load_points=reference.load_points, contact=exp["contact"],
        guess=dict(q=reference.coordinates, u=reference.speeds, a=reference.accelerations,
                   tau=reference.torques, G=reference.ground_reactions, jerk=reference.jerk),
        coordinate_target=reference.coordinates,
        coordinate_error=np.where(model.rotational, np.radians(coordinate_error_deg),
                                  translation_error_m),
        torque_target=reference.torques, torque_error=float(control_error), grf_target=None,
        grf_error=np.tile(np.r_[[errors["force_error"]] * 3,
                                [errors["free_moment_error"]] * 3], nb),
        jerk_error=np.full(len(model.free), float(jerk_error)),
        periodic_exclude=[forward] if forward else [],
        ipopt=dict(ipopt or {}, max_iter=int(max_iterations)),
        target_period=T,
        fixed_start={c: float(reference.coordinates[0, model.index[c]]) for c in invariant},
        speed_goal={forward: float((reference.coordinates[-1, model.index[forward]] -
                                    reference.coordinates[0, model.index[forward]]) / T)}
        if forward else {},
        torque_limits={key: (float(v[0]), float(v[1])) for key, v in torque_limits.items()},
        coordinate_bounds=coordinate_bounds(model, reference.coordinates),
        foot_contact=contact)
    muscle_settings = {}
    if muscles is not None:
        spec, muscles, muscle_settings = _synergy_design_spec(
            spec, model, reference, muscles, strength, strength_bounds,
            synergy_activation_error, activation_effort_error, assistive_torques,
            assistive_nodes, interventions)
        spec = replace(spec, target_period=None)   # targets by normalized time (phase)
    sol = solve_collocation(model, spec, "design", results_dir, resume=resume,
                            show_progress=show_progress)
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
    result = tracking_result("design", model, spec, sol, reference.coordinates, reference.torques,
                             reference.ground_reactions, settings, exclude)
    if muscles is not None:
        result = synergy_design_result(result, model, spec, muscles, sol)
    result.metrics["reference_final_time"] = T
    result.metrics["final_time_change_percent"] = float(100 * (sol["T"] - T) / T)
    contact_metrics(result, contact, exp)
    result.metrics.pop("experimental_kinematics_force_rmse", None)
    result.metrics.update(gait_measures(result))
    if results_dir is not None:
        result.save(results_dir)
    return result


def synergy_design_result(result: TrackingResult, model, spec, muscles: MuscleActuation,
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
    result = synergy_result(result, model, final, sol, spec.synergy_target)
    if spec.added_excitation is not None:   # activations include the stimulation
        moments, activations = final.evaluate(model, sol["q"], sol["u"], sol["c"],
                                              spec.added_excitation)
        result.muscle_moments, result.activations = moments, activations
        result.metrics["max_activation"] = float(activations.max())
        result.metrics["min_activation"] = float(activations.min())
    result.metrics["strength"] = dict(zip(final.muscle_names,
                                          final.strength_vector().tolist()))
    n = len(spec.phase)
    added = {c: np.zeros(n) for c in muscles.coordinates}
    if spec.assistive_torques:
        B = periodic_interpolation(spec.phase, spec.assistive_nodes)
        assist = {c: B @ sol["assist"][:, k] for k, c in enumerate(spec.assistive_torques)}
        result.metrics["assistive_torques"] = {c: v.tolist() for c, v in assist.items()}
        for c, v in assist.items():
            added[c] = added[c] + v
    fixed = {c: np.asarray(spec.prescribed_torques.get(c, np.zeros(n)), dtype=float) +
             (orthosis_moment(*spec.orthoses[c], sol["q"][:, model.index[c]])
              if c in spec.orthoses else 0.0)
             for c in sorted(set(spec.prescribed_torques) | set(spec.orthoses))}
    if fixed:
        result.metrics["intervention_moments"] = {c: v.tolist() for c, v in fixed.items()}
        for c, v in fixed.items():
            added[c] = added[c] + v
    if spec.assistive_torques or fixed or spec.added_excitation is not None:
        total = result.muscle_moments + np.column_stack([added[c] for c in muscles.coordinates])
        ids = [model.actuated_index[model.actuated.index(c)] for c in muscles.coordinates]
        result.metrics["max_muscle_moment_error"] = float(
            np.abs(total - sol["tau_id"][:, ids]).max())
    return result


