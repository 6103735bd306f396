"""The shape of the package: the public names the chapters rely on, no private names or
worker calls in the chapters, no import cycle among nmsm modules, and file sizes a reader
can take in."""
import ast
import importlib
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "nmsm"

# every nmsm name the chapters used before the package was reorganized (module, attribute):
# each must still resolve, so a learner's notebook written against them keeps working
CHAPTER_NAMES = """
nmsm.contact element_force spring_force
nmsm.datasets uf_subject_3
nmsm.dynamics Skeleton
nmsm.dynamics.Skeleton from_osim
nmsm.gait CycleEvents contact_events cycle_measures
nmsm.gcp frame_function model_reactions run sample_settings spline_basis
nmsm.io read_storage read_trc
nmsm.jmp Trial inverse_kinematics_errors joint_axis personalize read_ik_marker_weights
    tasks_from_reference_settings
nmsm.metabolics MODELS MetabolicParameters MuscleState OPENSIM_SPECIFIC_TENSION
    SLOW_TWITCH_FRACTIONS SPECIFIC_TENSION UCHIDA_SPECIFIC_TENSIONS bhargava2004
    bhargava2004_smooth cost_of_transport_by_model cycle_summary fiber_and_tendon_work
    heat_rate_at_constant_activation joint_mechanical_work metabolic_cost muscle_mass
    rigid_tendon_state slow_twitch_fraction umberger2010 umberger2010_smooth
nmsm.metabolics.MetabolicParameters from_muscles
nmsm.metabolics_phase SETTINGS_TEMPLATE run_settings
nmsm.model Model
nmsm.model.Model load
nmsm.mtp CostTerm DEFAULT_BOUNDS MTPOptions PassiveTrial VARIABLES WHOLE_LEG_CHANNEL_MUSCLES
    WHOLE_LEG_COORDINATES WHOLE_LEG_MISSING_GROUPS WHOLE_LEG_UNUSED_CHANNELS calibrate
    default_cost_terms evaluate_model initialize_lengths passive_moments read_osim_groups
    read_reference_results setup_from_reference trial_with_surrogate whole_leg_setup
nmsm.muscle MuscleParameters elastic_tendon_states muscle_moments muscle_tendon_force
nmsm.muscle.MuscleParameters from_osim
nmsm.ncp CostTerms choose_synergy_count load_ncp_data match_synergies model_moments
    optimize_synergies sample_chain sample_data vaf_curve variance_accounted_for
nmsm.ocp ContactModel TorqueDrivenModel TrackingResult design load_gait_data
    load_sample_gait_data result_metabolic_cost sample_foot_contact sample_muscle_actuation
    track verify
nmsm.ocp.TrackingResult load
nmsm.opensim_bridge call
nmsm.preprocessing SETTINGS_TEMPLATE butterworth_filter emg_envelope emg_steps filtfilt_gain
    gait_events_from_grf gait_events_from_markers lowpass_markers normalize_emg resample_cycle
    run_settings split_cycles
nmsm.sarcoma ABSENT_MUSCLES CONTACT_EVENT_THRESHOLD PSOAS_STRENGTHS outcomes
    post_surgery_actuation resection_table run_study surgery_scales whole_leg_actuation
nmsm.settings load_settings
nmsm.static_optimization elastic_static_optimization energy_static_optimization moment_model
    read_muscle_analysis read_osimx_parameters solve_with_qpoases static_optimization
nmsm.stats ancova
nmsm.surrogate accuracy_report base_pose fit_surrogate model_geometry sample_poses
nmsm.viewer Viewer compare_motions motion_coordinates
"""


def _chapter_names():
    entries, owner = [], None
    for line in CHAPTER_NAMES.strip().splitlines():
        words = line.split()
        if not line.startswith(" "):
            owner, words = words[0], words[1:]
        entries += [(owner, w) for w in words]
    return entries


def _resolve(owner: str):
    parts = owner.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(owner)


@pytest.mark.parametrize("owner,name", _chapter_names(),
                         ids=[f"{o}.{n}" for o, n in _chapter_names()])
def test_names_the_chapters_used_still_resolve(owner, name):
    value = getattr(_resolve(owner), name)      # AttributeError when the name is gone
    if callable(value):                         # nmsm's own function or class, not a stand-in
        assert getattr(value, "__module__", "").startswith("nmsm"), (owner, name, value)
    else:                                       # a constant that still holds something
        assert value is not None and (not hasattr(value, "__len__") or len(value) > 0)


def _notebook_code(path):
    cells = json.loads(path.read_text())["cells"]
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    return "\n".join(line for line in code.splitlines()
                     if not line.lstrip().startswith(("%", "!")))


def _nmsm_uses(tree):
    """(alias target, attribute) for every attribute of an imported nmsm module or name, and
    every name imported from nmsm."""
    aliases, uses = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "nmsm":
                    aliases[a.asname or a.name] = a.name
                    uses.append((a.name, None))
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "nmsm":
            for a in node.names:
                aliases[a.asname or a.name] = f"{node.module}.{a.name}"
                uses.append((node.module, a.name))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and node.value.id in aliases:
            uses.append((aliases[node.value.id], node.attr))
    return uses


@pytest.mark.parametrize("path", sorted((ROOT / "notebooks").glob("*.ipynb")),
                         ids=lambda p: p.stem)
def test_chapters_use_public_names_and_no_worker_calls(path):
    uses = _nmsm_uses(ast.parse(_notebook_code(path)))
    private = sorted({f"{m}.{a}" for m, a in uses
                      if any(part.startswith("_") for part in f"{m}.{a or ''}".split("."))
                      and not (a or "").startswith("__")})
    assert not private, f"{path.name} uses private nmsm names: {private}"
    bridge = sorted({f"{m}.{a}" for m, a in uses if "opensim_bridge" in f"{m}.{a}"})
    assert not bridge, f"{path.name} calls the OpenSim worker directly: {bridge}"


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, modules) -> set:
    """nmsm modules imported anywhere in ``path`` (module level or inside functions);
    ``from package import submodule`` imports the submodule (the package is already being
    imported), ``from module import name`` the module."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    tree = ast.parse(path.read_text())
    # a module-level __getattr__ (PEP 562) serving old names lazily is not an import of the
    # module: it runs only when someone asks for an old name, after both are imported
    hooks = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "__getattr__"]
    skipped = {id(n) for hook in hooks for n in ast.walk(hook)}
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "nmsm"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.split(".")[0] != "nmsm":
                continue
            for a in node.names:
                submodule = f"{module}.{a.name}"
                found.add(submodule if submodule in modules else module)
    return found


def _graph():
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for imported in _imports(path, modules):
            # the module itself, or the module an attribute import comes from
            while imported and imported not in modules:
                imported = imported.rpartition(".")[0]
            if imported and imported != name and imported != "nmsm":
                targets.add(imported)
        graph[name] = targets
    return graph


def _cycle(graph):
    state, stack = {}, []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_no_import_cycle_among_nmsm_modules():
    graph = _graph()
    assert len(graph) > 20
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_mtp_and_ncp_share_the_synergy_tools_without_importing_each_other():
    graph = _graph()
    mtp = {m for m in graph if m.startswith("nmsm.mtp")}
    ncp = {m for m in graph if m.startswith("nmsm.ncp")}
    assert not ncp & set().union(*(graph[m] for m in mtp))
    assert not mtp & set().union(*(graph[m] for m in ncp))
    assert "nmsm.synergies" in set().union(*(graph[m] for m in mtp))
    assert "nmsm.synergies" in set().union(*(graph[m] for m in ncp))


# the rows of CONTRIBUTING.md's layout map, lowest first: a module imports only modules of
# its own row or of the rows before it (first matching prefix decides)
LAYERS = (
    ("errors", "runtime", "settings", "cache", "datasets", "backend", "batch", "console"),
    ("_opensim",),
    ("io", "c3d_format", "model", "opensim_bridge"),
    ("results", "ipopt"),
    ("splines", "dynamics", "contact", "muscle_curves", "elastic_tendon", "muscle",
     "metabolics", "synergies", "stats", "gait"),
    ("reference_files",),
    ("preprocessing", "jmp", "surrogate", "mtp", "mtp_data", "mtp_calibration", "gcp",
     "gcp_foot", "gcp_calibration", "ncp", "ncp_data", "static_optimization",
     "metabolics_phase", "ocp"),
    ("samples",),
    ("contralateral", "trunk_muscles", "trunk_synergies"),
    ("sarcoma", "sarcoma_sweep", "metabolic_comparison", "viewer", "viewer_scene",
     "viewer_meshes", "cli", "sarcoma_actuation",
     "ocp.settings", "book", "challenge", "exercise_checks", "exercise_solutions", "exercises",
     "lab", "workshop", "workflow", "convert", "doctor", "book_check"),
)


def _layer(module: str):
    name = module.removeprefix("nmsm.")
    best = None
    for row, parts in enumerate(LAYERS):
        for part in parts:
            if name == part or name.startswith(part + "."):
                if best is None or len(part) > best[1]:
                    best = (row, len(part))
    return None if best is None else best[0]


def test_every_module_imports_only_its_row_or_rows_before_it():
    graph = _graph()
    unplaced = sorted(m for m in graph if m != "nmsm" and _layer(m) is None)
    assert not unplaced, f"modules missing from LAYERS (and CONTRIBUTING.md): {unplaced}"
    # a package's __init__ re-exports its own modules (nmsm.ocp gathers ocp.settings ...)
    upward = sorted(f"{m} -> {t}" for m, targets in graph.items() for t in targets
                    if m != "nmsm" and _layer(t) > _layer(m) and not t.startswith(m + "."))
    assert not upward, "imports from a higher row: " + "; ".join(upward)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_file_over_its_size_limit():
    too_long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        limit = 600 if "ocp" in path.relative_to(PACKAGE).parts[:-1] else 1000
        lines = len(path.read_text().splitlines())
        if lines > limit:
            too_long.append(f"{path.relative_to(ROOT)}: {lines} lines (limit {limit})")
    assert not too_long, "; ".join(too_long)
