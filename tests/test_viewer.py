"""nmsm.viewer: meshes, placement, muscle lines, forces, markers, export, rendering, CLI.

Oracles: OpenSim's own mesh loader and frame transforms (through the worker), OpenSim's
muscle lengths, synthetic force/marker tables with known answers, and screenshots of the
exported page rendered by headless Chromium.
"""
from __future__ import annotations

import base64
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
import warnings

import numpy as np
import pandas as pd
import pytest

from nmsm import datasets, viewer
from nmsm.errors import DataError
from nmsm.opensim_bridge import call

MODELS = datasets.uf_subject_3() / "models"
SCALED = str(MODELS / "UF_Subject_3_Scaled.osim")
GEOMETRY = MODELS / "Geometry"


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def scene():
    """One viewer of the scaled full-body model (bones, markers, muscles), reused."""
    v = viewer.Viewer(SCALED, port=_free_port())
    yield v
    v.close()


def _pose(geometry, **values):
    """Default pose with some coordinates set (rad/m), coupled ones NaN."""
    q = np.array([c["default_value"] for c in geometry.coordinates], dtype=float)
    names = [c["name"] for c in geometry.coordinates]
    for k, v in values.items():
        q[names.index(k)] = v
    for c in geometry.couplers:
        q[names.index(c["dependent"])] = np.nan
    return q


# --------------------------------------------------------------------------- meshes

def test_vtp_reader_matches_opensim_loader():
    for name in ("r_femur.vtp", "hat_skull.vtp", "r_pelvis.vtp"):
        v, f = viewer.read_vtp(GEOMETRY / name)
        v_os, f_os = call("viewer.load_mesh", str(GEOMETRY / name))
        assert v.shape == v_os.shape and v.shape[0] > 100
        np.testing.assert_allclose(v, v_os, atol=1e-9)
        np.testing.assert_array_equal(f, f_os)


def test_stl_reader_matches_opensim_loader():
    v, f = viewer.read_stl(GEOMETRY / "r_talus.stl")
    v_os, f_os = call("viewer.load_mesh", str(GEOMETRY / "r_talus.stl"))
    assert len(f) == 194 and len(v) == 99  # 582 corners merged into 99 vertices
    # same vertices, numbered by first appearance as OpenSim does, and the same triangles
    np.testing.assert_array_equal(v, v_os)
    np.testing.assert_array_equal(f, f_os)


def test_malformed_vtp_names_the_file(tmp_path):
    text = (GEOMETRY / "r_patella.vtp").read_text()
    bad = tmp_path / "bad_patella.vtp"
    bad.write_text(text.replace("<Points>", "<Points>\n<!-- -->", 1).replace(
        'format="ascii">', 'format="ascii">\n 0.1 oops', 2))
    with pytest.raises(DataError, match=r"bad_patella\.vtp.*not a number"):
        viewer.read_mesh(bad)
    truncated = tmp_path / "cut.vtp"
    truncated.write_text(text[: len(text) // 2])
    with pytest.raises(DataError, match=r"cut\.vtp"):
        viewer.read_mesh(truncated)


def test_binary_stl_reads_like_ascii(tmp_path):
    v, f = viewer.read_stl(GEOMETRY / "r_talus.stl")
    corners = v[f].astype("<f4")
    rec = np.zeros(len(f), dtype=[("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["v"] = corners
    path = tmp_path / "talus_binary.stl"
    path.write_bytes(b"\0" * 80 + len(f).to_bytes(4, "little") + rec.tobytes())
    vb, fb = viewer.read_stl(path)
    np.testing.assert_allclose(vb[fb], corners, atol=0)
    assert len(vb) == len(v)


def test_bones_are_placed_like_opensim(scene):
    """Mesh vertices (scale factors + frame offsets baked in, moved by the body transform)
    equal OpenSim's placement of the same mesh in ground, at a non-trivial pose."""
    g = scene.geometry
    q = _pose(g, pelvis_tx=0.3, pelvis_ty=0.9, pelvis_rotation=0.4, hip_flexion_r=0.7,
              knee_angle_r=1.0, ankle_angle_r=0.3, lumbar_extension=-0.2)
    bodies = ["pelvis", "femur_r", "tibia_r", "talus_r", "torso"]
    T = call("body_transforms", SCALED, q[None], bodies)[0]
    checked = 0
    for m in g.meshes:
        if m.body not in bodies:
            continue
        Tb = T[bodies.index(m.body)]
        ours = m.vertices.astype(float) @ Tb[:3, :3].T + Tb[:3, 3]
        theirs = call("viewer.geometry_vertices_in_ground", SCALED, q, m.source)
        np.testing.assert_allclose(ours, theirs, atol=2e-6)  # float32 vertices, ~1e-7 m
        checked += 1
    assert checked >= 6  # pelvis has 3 meshes, femur, tibia (2), talus, torso pieces


def test_pelvis_meshes_are_scaled():
    """The scaled model's pelvis meshes are the file's points times 1.0772."""
    g = viewer.model_geometry(SCALED)
    pelvis = [m for m in g.meshes if m.body == "pelvis"]
    raw, _ = viewer.read_vtp(GEOMETRY / "r_pelvis.vtp")
    r_pelvis = next(m for m in pelvis if len(m.vertices) == len(raw))
    np.testing.assert_allclose(r_pelvis.vertices, raw * 1.07719229227189, atol=1e-6)


def test_missing_mesh_warns_and_draws_a_box(tmp_path):
    model = tmp_path / "model.osim"
    shutil.copy(SCALED, model)
    (tmp_path / "Geometry").mkdir()
    for f in GEOMETRY.iterdir():
        if f.name != "r_femur.vtp":
            os.symlink(f, tmp_path / "Geometry" / f.name)
    with pytest.warns(UserWarning, match=r"r_femur\.vtp.*femur_r"):
        g = viewer.model_geometry(model)
    assert [m[2] for m in g.missing] == ["r_femur.vtp"]
    assert len(g.meshes) == 80  # every other bone is still drawn
    with pytest.warns(UserWarning, match="r_femur.vtp"):
        v = viewer.Viewer(model, port=_free_port(), muscles=False, gui=False)
    try:
        boxes = [h for h in v.skeletons["model"].meshes if type(h).__name__ == "BoxHandle"]
        assert len(boxes) == 1
    finally:
        v.close()


# --------------------------------------------------------------------------- motions

def test_motion_columns_must_be_model_coordinates(scene):
    df = pd.DataFrame({"hip_flexion_r": [0.0, 0.1], "hip_flexion_x": [0.0, 0.2]}, index=[0.0, 0.1])
    with pytest.raises(DataError, match="hip_flexion_x"):
        scene.add_motion(df)


def test_motion_file_with_unknown_column(tmp_path, scene):
    path = tmp_path / "bad.mot"
    path.write_text("bad\nversion=1\nnRows=2\nnColumns=3\ninDegrees=yes\nendheader\n"
                    "time\thip_flexion_r\tnot_a_coordinate\n0\t10\t1\n0.01\t11\t2\n")
    with pytest.raises(DataError, match=r"bad\.mot.*not_a_coordinate"):
        scene.add_motion(path)


def test_motion_in_degrees_and_coupled_coordinates(scene):
    g = scene.geometry
    df = pd.DataFrame({"hip_flexion_r": [0.0, 45.0], "pelvis_ty": [0.9, 1.0],
                       "knee_angle_r": [0.0, 60.0], "knee_angle_r_beta": [5.0, 5.0]},
                      index=[0.0, 0.5])
    df.attrs["in_degrees"] = True
    with pytest.warns(UserWarning, match="default values"):
        t, q = viewer.motion_coordinates(g, df)
    names = [c["name"] for c in g.coordinates]
    np.testing.assert_allclose(q[:, names.index("hip_flexion_r")], [0.0, np.pi / 4])
    np.testing.assert_allclose(q[:, names.index("pelvis_ty")], [0.9, 1.0])  # translation as is
    assert np.isnan(q[:, names.index("knee_angle_r_beta")]).all()  # from its coupler
    full = call("coupled_pose", g.path, q)
    assert np.all(np.isfinite(full))


def test_animation_poses_follow_opensim(scene):
    """After set_time the body frames sit where OpenSim puts the bodies for that frame."""
    g = scene.geometry
    tt = np.linspace(0.0, 1.0, 11)
    df = pd.DataFrame({c["name"]: c["default_value"] for c in g.coordinates
                       if c["name"] not in {k["dependent"] for k in g.couplers}}, index=tt)
    base = scene.add_motion(df, name="still")  # drives the model already drawn
    df["hip_flexion_l"] = 0.8 * tt
    df["pelvis_tx"] = tt
    scene.add_motion(df, name="ramp", opacity=0.4, markers=False)  # a translucent copy
    assert set(scene.skeletons) == {base, "ramp"}
    assert scene.skeletons[base].meshes[0].opacity is None  # opaque
    scene.set_time(0.62)  # nearest sample: t = 0.6
    _, q = viewer.motion_coordinates(g, df)
    T = call("body_transforms", SCALED, q[6:7])[0]
    sk = scene.skeletons["ramp"]
    b = g.bodies.index("femur_l")
    np.testing.assert_allclose(sk.frames["femur_l"].position, T[b, :3, 3], atol=1e-9)
    w = sk.frames["femur_l"].wxyz
    R = T[b, :3, :3]
    # quaternion -> matrix, compare
    a, x, y, z = w
    Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - a * z), 2 * (x * z + a * y)],
                   [2 * (x * y + a * z), 1 - 2 * (x * x + z * z), 2 * (y * z - a * x)],
                   [2 * (x * z - a * y), 2 * (y * z + a * x), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(Rq, R, atol=1e-9)
    assert sk.meshes[0].opacity == pytest.approx(0.4)


def test_joint_frames_meet_at_the_joint_centre():
    """Parent and child frames of a rotational joint coincide in ground at any pose, as
    placed from the scene's frame offsets and OpenSim's body transforms."""
    v = viewer.Viewer(SCALED, port=_free_port(), joint_frames=True, muscles=False,
                      markers=False, gui=False)
    try:
        g = v.geometry
        q = _pose(g, hip_flexion_r=0.6, hip_adduction_r=-0.2, knee_angle_r=1.1,
                  ankle_angle_r=-0.3, pelvis_rotation=0.5, pelvis_tx=0.2)
        T = dict(zip(g.bodies, call("body_transforms", SCALED, q[None])[0]))
        T["ground"] = np.eye(4)
        for name in ("hip_r", "knee_r", "ankle_r", "mtp_r"):
            j = next(j for j in g.joints if j["name"] == name)
            parent = T[j["parent_body"]] @ np.asarray(j["parent_transform"])
            child = T[j["child_body"]] @ np.asarray(j["child_transform"])
            if name != "knee_r":  # the knee translates with its angle
                np.testing.assert_allclose(child[:3, 3], parent[:3, 3], atol=1e-9)
            assert v.server.scene.get_handle_by_name(f"/model/{j['child_body']}/{name}_child")
    finally:
        v.close()


def test_model_markers_are_opensim_marker_positions(scene):
    """The scene's marker locations (in body frames) placed by the body transforms give
    OpenSim's marker positions in ground."""
    g = scene.geometry
    q = _pose(g, hip_flexion_r=0.5, knee_angle_r=0.8, pelvis_list=0.1)
    pos = call("marker_positions", SCALED, q[None])[0]
    T = call("body_transforms", SCALED, q[None], [m["body"] for m in g.markers])[0]
    ours = np.array([Tk[:3, :3] @ m["location"] + Tk[:3, 3] for Tk, m in zip(T, g.markers)])
    np.testing.assert_allclose(ours, pos, atol=1e-12)


def test_muscle_lines_have_opensim_lengths():
    q = _pose(viewer.model_geometry(SCALED), hip_flexion_r=0.4, knee_angle_r=0.6,
              ankle_angle_r=0.2)
    names = ["bflh_r", "edl_r", "soleus_r", "addbrev_r", "recfem_r"]
    paths = call("viewer.muscle_paths", SCALED, q[None], names)[0]
    lengths, _ = call("muscle_geometry", SCALED, q[None], names)
    for name, pts, length in zip(names, paths, lengths[0]):
        polyline = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
        # straight segments through the points equal the path length, except over a wrap
        # surface where the path follows the arc between the two tangent points
        assert polyline <= length + 1e-9, name
        assert polyline > 0.97 * length, name
    no_wrap = names.index("bflh_r")
    pts = paths[no_wrap]
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() == pytest.approx(
        lengths[0, no_wrap], abs=1e-9)


def test_activation_colours_muscle_lines(scene):
    acts = pd.DataFrame({"soleus_r": [0.0, 1.0], "bflh_r": [1.0, 0.0]}, index=[0.0, 1.0])
    name = next(iter(scene.skeletons))
    scene.set_activations(acts, motion=name)
    sk = scene.skeletons[name]
    scene.set_time(0.9)  # nearest activation sample: t = 1.0
    cols = sk.muscle_handle.colors
    # segments are in muscle order; find soleus_r's by counting points of earlier muscles
    counts = [max(len(p) - 1, 0) for p in sk.muscle_paths[sk.shown]]
    start = sum(counts[: scene.geometry.muscles.index("soleus_r")])
    assert tuple(cols[start, 0]) == viewer.MUSCLE_ACTIVE_COLOR
    start = sum(counts[: scene.geometry.muscles.index("bflh_r")])
    assert tuple(cols[start, 0]) == viewer.MUSCLE_REST_COLOR
    np.testing.assert_array_equal(viewer.activation_colors(0.5),
                                  np.round((np.array(viewer.MUSCLE_REST_COLOR) +
                                            viewer.MUSCLE_ACTIVE_COLOR) / 2))
    with pytest.raises(DataError, match="not_a_muscle"):
        scene.set_activations(pd.DataFrame({"not_a_muscle": [0.1]}, index=[0.0]), motion=name)


# --------------------------------------------------------------------------- markers, forces

def test_experimental_markers_and_gaps(scene):
    cols = pd.MultiIndex.from_product([["A", "B"], ["x", "y", "z"]])
    data = np.array([[0, 1, 0, 1, 1, 1], [0.1, 1, 0, np.nan, np.nan, np.nan]])
    df = pd.DataFrame(data, index=[0.0, 0.5], columns=cols)
    scene.add_experimental_markers(df, name="exp_test")
    scene.set_time(0.5)
    h = scene.server.scene.get_handle_by_name("/exp_test")
    np.testing.assert_allclose(h.batched_positions[0], [0.1, 1, 0], atol=1e-7)
    assert h.batched_scales[1] == 0.0 and h.batched_scales[0] > 0  # gap hidden


def test_ground_reaction_arrows_start_at_centre_of_pressure(scene):
    t = [0.0, 0.5]
    df = pd.DataFrame({"ground_force_1_vx": [50.0, 0.0], "ground_force_1_vy": [800.0, 2.0],
                       "ground_force_1_vz": [-20.0, 0.0], "ground_force_1_px": [0.8, 0.8],
                       "ground_force_1_py": [0.0, 0.0], "ground_force_1_pz": [0.2, 0.25]},
                      index=t)
    names = scene.add_ground_reactions(df, metres_per_newton=0.001, name="grf_test")
    assert names == ["ground_force_1"]
    h = scene.server.scene.get_handle_by_name("/grf_test/ground_force_1")
    scene.set_time(0.0)
    np.testing.assert_allclose(h.points[0], [[0.8, 0.0, 0.2], [0.85, 0.8, 0.18]], atol=1e-6)
    assert h.visible
    scene.set_time(0.5)  # 2 N: below the 10 N threshold
    assert not h.visible
    # moments about a fixed point (as in the sample's processed GRF): the arrow starts
    # at the centre of pressure C, where M = (C - P) x F + free moment
    P, C = np.array([0.8, 0.0, 0.2]), np.array([0.55, 0.0, 0.37])
    F, free = np.array([60.0, 700.0, 30.0]), np.array([0.0, 4.0, 0.0])
    M = np.cross(C - P, F) + free
    wrench = pd.DataFrame([dict(zip(
        [f"ground_force_2_{a}" for a in ("vx", "vy", "vz", "px", "py", "pz")] +
        [f"ground_moment_2_m{a}" for a in "xyz"], [*F, *P, *M]))] * 2, index=t)
    scene.add_ground_reactions(wrench, metres_per_newton=0.001, name="grf_moment")
    h2 = scene.server.scene.get_handle_by_name("/grf_moment/ground_force_2")
    scene.set_time(0.0)
    np.testing.assert_allclose(h2.points[0], [C, C + F * 0.001], atol=1e-6)
    np.testing.assert_allclose(viewer.centre_of_pressure(F[None], P[None], M[None])[0], C,
                               atol=1e-12)
    bad = df.drop(columns=["ground_force_1_pz"])
    with pytest.raises(DataError, match="ground_force_1_pz"):
        scene.add_ground_reactions(bad, name="grf_bad")


def test_contact_elements_follow_a_body(scene):
    pts = np.array([[0.0, -0.02, 0.0], [0.1, -0.02, 0.0]])
    vals = np.array([[0.0, 100.0], [50.0, 0.0]])
    scene.add_contact_elements(pts, vals, time=[0.0, 0.5], body="calcn_r", name="springs")
    sk = next(iter(scene.skeletons.values()))
    h = scene.server.scene.get_handle_by_name(f"{sk.root}/calcn_r/springs")
    scene.set_time(0.0)
    np.testing.assert_array_equal(h.batched_colors[1], [250, 130, 0])  # the largest value
    np.testing.assert_array_equal(h.batched_colors[0], [150, 150, 150])
    with pytest.raises(DataError, match="columns"):
        scene.add_contact_elements(pts, np.ones(3), name="bad_springs")


# --------------------------------------------------------------------------- export

def _decode(page):
    """The recording embedded in an exported page: its msgpack payload."""
    import msgspec
    import zstandard

    start = page.index('__VISER_EMBED_DATA__="') + len('__VISER_EMBED_DATA__="')
    raw = base64.b64decode(page[start: page.index('"', start)])
    inner = zstandard.ZstdDecompressor().decompressobj().decompress(raw[8:])
    n = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8: 8 + n])


def test_recording_holds_every_frame():
    v = viewer.Viewer(SCALED, port=_free_port(), muscles=False, markers=False, gui=False)
    try:
        g = v.geometry
        tt = np.linspace(0.0, 1.0, 5)
        df = pd.DataFrame({"hip_flexion_r": 0.5 * tt, "pelvis_ty": 0.95 + 0 * tt}, index=tt)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            v.add_motion(df)
        payload = _decode(v.record(n_frames=5, speed=0.5))
        assert payload["durationSeconds"] == pytest.approx(5 * 0.25 / 0.5)
        stamps = sorted({round(t, 6) for t, _ in payload["messages"]})
        assert stamps == pytest.approx([0.0, 0.5, 1.0, 1.5, 2.0])  # last frame held 0.5 s
        # the right femur turns in every recorded frame after the first
        turns = [t for t, m in payload["messages"] if m.get("type") == "SetOrientationMessage"
                 and m.get("name", "").endswith("/femur_r")]
        assert sorted(round(t, 6) for t in turns if t > 0) == pytest.approx([0.5, 1.0, 1.5, 2.0])
        meshes = [m for _, m in payload["messages"] if m.get("type") == "MeshMessage"]
        assert len(meshes) == len(g.meshes)
    finally:
        v.close()


def _screenshot(html_path, png_path, budget_ms):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        message = "headless Chromium is needed for this test: apt-get install -y chromium"
        if os.environ.get("NMSM_REQUIRE_CHROMIUM") == "1":  # set by CI (.ci/run)
            pytest.fail(message)
        pytest.skip(message)
    if os.path.exists(png_path):
        os.remove(png_path)
    # Chromium's helper processes may outlive a killed browser and keep writing to the
    # profile: run it in its own process group, kill the group, tolerate cleanup errors
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        browser = subprocess.Popen([chromium, "--headless", "--no-sandbox", "--disable-gpu",
                                    "--disable-quic", "--no-first-run",
                                    "--disable-background-networking",
                                    "--disable-component-update", "--disable-sync",
                                    f"--user-data-dir={profile}", "--window-size=640,400",
                                    f"--virtual-time-budget={budget_ms}",
                                    f"--screenshot={png_path}", f"file://{html_path}"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   start_new_session=True)
        try:
            # a drawn page is shot in 7-15 s of wall time; Chromium's software renderer
            # stalls now and then (seen in ~1 of 4 runs on 2 cores) and writes nothing
            browser.wait(timeout=45)
        except subprocess.TimeoutExpired:
            os.killpg(browser.pid, signal.SIGKILL)
            browser.wait()
            return None  # a stalled software renderer: the caller tries again
        finally:
            try:
                os.killpg(browser.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    import matplotlib.image

    assert os.path.isfile(png_path), "Chromium wrote no screenshot"
    return (matplotlib.image.imread(png_path)[..., :3] * 255).astype(int)


def _render(html_path, png_path):
    """Screenshot of the page once its scene is drawn. The client redraws continuously and
    Chromium renders every frame in software, so the virtual-time budget is kept short
    (a small window, 1.5 s: ~10 s of wall time); on a loaded machine the scene, or the
    camera's move onto the pelvis, can arrive later than that, and the renderer sometimes
    stalls: the shot is taken again with longer budgets."""
    img = None
    for budget in (1500, 3000, 5000, 8000, 15000, 15000):
        shot = _screenshot(html_path, png_path, budget)
        if shot is None:
            continue
        img = shot
        h, w, _ = img.shape
        # accept once the centre is drawn as fully as the assertions below need (a
        # partly streamed scene would shift the skeleton's centroid)
        if (img[h // 8: 7 * h // 8, w // 2 - 120: w // 2 + 120].min(axis=2) < 225).mean() > 0.04:
            break
    assert img is not None, "Chromium timed out on every attempt"
    return img


def test_exported_scene_renders_bones_in_headless_chromium(tmp_path):
    v = viewer.Viewer(SCALED, port=_free_port(), muscles=False, markers=False, gui=False,
                      ground=False)
    try:
        tt = np.array([0.0, 1.0])
        df = pd.DataFrame({"pelvis_ty": [0.95, 0.95], "hip_flexion_r": [0.0, 1.3],
                           "knee_angle_r": [0.0, 1.6], "hip_flexion_l": [0.0, -0.5],
                           "arm_flex_r": [0.0, 1.4], "elbow_flex_r": [0.0, 1.5]}, index=tt)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            v.add_motion(df)
        images = []
        for k, t in enumerate(tt):
            html = v.save_html(tmp_path / f"pose_{k}.html", n_frames=1, time=t)
            images.append(_render(html, str(tmp_path / f"pose_{k}.png")))
    finally:
        v.close()
    for img in images:
        h, w, _ = img.shape
        drawn = img.min(axis=2) < 225  # background is white; bones are shaded ivory
        # the skeleton stands in the middle of the picture (camera aims at the pelvis)
        centre = drawn[h // 8: 7 * h // 8, w // 2 - 120: w // 2 + 120]
        assert centre.mean() > 0.03, f"only {centre.mean():.1%} of the centre is drawn"
        # nothing at the far left and right (the viewer's notice top left and its
        # button top right aside)
        sides = np.concatenate([drawn[int(0.4 * h):, : w // 6].ravel(),
                                drawn[h // 8:, -w // 6:].ravel()])
        assert sides.mean() < 0.01
        ys, xs = np.nonzero(drawn[h // 8:, w // 6: -w // 6])
        assert abs(xs.mean() + w // 6 - w / 2) < 60
    changed = np.abs(images[0] - images[1]).max(axis=2) > 40
    assert changed.mean() > 0.005, "two different poses gave the same picture"


def test_live_playback_advances_the_timeline():
    v = viewer.Viewer(SCALED, port=_free_port(), muscles=False, markers=False)
    try:
        tt = np.linspace(0.0, 1.0, 11)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            name = v.add_motion(pd.DataFrame({"hip_flexion_r": tt}, index=tt))
        sk, gui = v.skeletons[name], v._gui
        assert sk.shown == 0 and gui["slider"].max == pytest.approx(1.0)
        gui["play"].value = True
        try:
            deadline = time.monotonic() + 20
            while sk.shown == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            gui["play"].value = False
        assert gui["slider"].value > 0.0 and sk.shown > 0
        time.sleep(0.1)
        gui["slider"].value = 0.62  # scrubbing the slider shows that time
        assert sk.shown == 6
    finally:
        v.close()


# --------------------------------------------------------------------------- command line

def test_cli_view_serves_until_interrupted():
    port = _free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    subject = datasets.uf_subject_3()
    proc = subprocess.Popen([sys.executable, "-m", "nmsm.cli", "view", SCALED,
                             "--port", str(port), "--no-muscles",
                             "--motion", str(subject / "preprocessed/IKData/gait_1.sto"),
                             "--grf", str(subject / "preprocessed/GRFData/gait_1.sto"),
                             "--markers", str(subject / "markers/GaitTrial_markers.trc")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        url = None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and url is None:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            if line.startswith("nmsm view: "):
                url = line.split()[2]
        assert url == f"http://127.0.0.1:{port}", proc.stderr.read() if url is None else url
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        assert proc.poll() is None  # still serving
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# --------------------------------------------------------------------------- prediction vs experiment

MUSCLES = ["soleus_r", "recfem_r", "bflh_r"]  # driven by the synthetic result


def _synthetic_prediction(n_intervals=20, final_time=1.25):
    """A synergy-driven result on the sample cycle with a known answer: every free
    coordinate a cubic in time, q = c0 + c1 s + c2 s^2 + c3 s^3 (s = t / T), so the
    piecewise-constant jerk integrates it exactly; per foot a force F(s) with known
    centre of pressure C(s) (moment about the load point P: (C - P) x F + free torque);
    activations s, 1 - s and 0.5 for three muscles. Its reference (the tracked targets)
    is the measured cycle at the nodes. Final time 1.25 s, the measured cycle 1.1 s."""
    from nmsm import ocp

    _, data = ocp.load_sample_gait_data()
    tm = ocp.TorqueDrivenModel(SCALED, data.load_bodies)
    qf = tm.free_from_full(data.coordinates)
    N, T = n_intervals, final_time
    t = np.linspace(0.0, T, N + 1)
    s = t / T
    c0, c1 = qf[0], qf[-1] - qf[0]
    c2 = np.where(tm.rotational, 0.3, 0.05)
    c3 = -c2
    S = s[:, None]
    q = c0 + c1 * S + c2 * S ** 2 + c3 * S ** 3
    u = (c1 + 2 * c2 * S + 3 * c3 * S ** 2) / T
    a = (2 * c2 + 6 * c3 * S) / T ** 2
    jerk = np.tile(6 * c3 / T ** 3, (N, 1))
    frames = np.arange(0, 101, 100 // N)  # the measured frames at the nodes' phases
    measured = data.loads[frames]
    P = measured[:, [3, 4, 5, 12, 13, 14]]
    G, forces, centres = [], [], []
    for k, side in enumerate((-1.0, 1.0)):
        F = np.column_stack([40 + 0 * s, 600 + 100 * np.sin(np.pi * s), 20 * side + 0 * s])
        C = np.column_stack([0.5 + 0.6 * s, 0 * s, 0.1 * side + 0.05 * s])
        M = np.cross(C - P[:, 3 * k:3 * k + 3], F) + np.array([0.0, 3.0, 0.0])
        G.append(np.hstack([F, M]))
        forces.append(F)
        centres.append(C)
    ref_G = np.hstack([measured[:, [0, 1, 2, 6, 7, 8]], measured[:, [9, 10, 11, 15, 16, 17]]])
    acts = np.column_stack([s, 1 - s, 0.5 + 0 * s])
    zeros = np.zeros((N + 1, len(tm.actuated)))
    result = ocp.SynergyTrackingResult(
        "tracking", SCALED, list(tm.free), list(tm.actuated), list(tm.residual),
        list(data.load_bodies), t, q, u, a, jerk, zeros, np.zeros((N + 1, len(tm.residual))),
        np.hstack(G), P, qf[frames], zeros, ref_G, {"success": True}, {}, {},
        muscle_names=MUSCLES, muscle_coordinates=[], synergy_weights=[[1.0, 1.0, 1.0]],
        synergy_activations=acts[:, :1], activations=acts, muscle_moments=np.zeros((N + 1, 0)),
        reference_synergy_activations=np.zeros((N + 1, 0)))
    return result, dict(model=tm, data=data, coefficients=(c0, c1, c2, c3), forces=forces,
                        centres=centres)


@pytest.fixture(scope="module")
def prediction():
    return _synthetic_prediction()


OFFSET = np.array([0.0, 0.0, 0.8])


@pytest.fixture(scope="module")
def comparison(prediction):
    result, known = prediction
    v = viewer.compare_motions(result, known["data"], offset=tuple(OFFSET), port=_free_port(),
                               metres_per_newton=0.001)
    yield v
    v.close()


def _frames_match(sk, q_full, bodies=("pelvis", "femur_r", "tibia_r", "calcn_l", "torso")):
    """The skeleton's body frames (relative to its root) are OpenSim's body transforms."""
    T = call("body_transforms", SCALED, np.atleast_2d(q_full), list(bodies))[0]
    for b, Tb in zip(bodies, T):
        np.testing.assert_allclose(sk.frames[b].position, Tb[:3, 3], atol=1e-9, err_msg=b)
        w = np.asarray(sk.frames[b].wxyz)
        a, x, y, z = w
        Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - a * z), 2 * (x * z + a * y)],
                       [2 * (x * y + a * z), 1 - 2 * (x * x + z * z), 2 * (y * z - a * x)],
                       [2 * (x * z - a * y), 2 * (y * z + a * x), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(Rq, Tb[:3, :3], atol=1e-9, err_msg=b)


def test_comparison_poses_follow_prediction_and_experiment(comparison, prediction):
    """At a normalized time between two nodes, the predicted model is at the exact cubic
    (forward kinematics of the free coordinates completed by the CasADi couplers), the
    ghosted experimental one at the measured frame of the same phase, shifted sideways."""
    result, known = prediction
    assert set(comparison.skeletons) == {"prediction", "experiment"}
    assert comparison.time_range == (0.0, 1.0)
    assert comparison._gui["slider"].label == "gait cycle (0-1)"
    pred, exp = comparison.comparison["prediction"], comparison.comparison["experiment"]
    assert pred.duration == pytest.approx(1.25) and exp.duration == pytest.approx(1.1)
    c0, c1, c2, c3 = known["coefficients"]
    for phase, frame in ((0.33, 33), (0.25, 25), (1.0, 100)):
        comparison.set_time(phase)
        q = c0 + c1 * phase + c2 * phase ** 2 + c3 * phase ** 3
        _frames_match(comparison.skeletons["prediction"], known["model"].full(q)[0])
        _frames_match(comparison.skeletons["experiment"], known["data"].coordinates[frame])
    root = comparison.server.scene.get_handle_by_name(comparison.skeletons["experiment"].root)
    np.testing.assert_allclose(root.position, OFFSET)
    assert comparison.skeletons["prediction"].meshes[0].opacity is None  # solid
    assert comparison.skeletons["experiment"].meshes[0].opacity == pytest.approx(0.35)


def test_comparison_arrows_start_at_the_centres_of_pressure(comparison, prediction):
    result, known = prediction
    data = known["data"]
    comparison.set_time(0.5)  # node 10, measured frame 50
    for k, body in enumerate(result.load_bodies):
        h = comparison.server.scene.get_handle_by_name(f"/predicted_ground_reactions/{body}")
        C, F = known["centres"][k][10], known["forces"][k][10]
        np.testing.assert_allclose(h.points[0], [C, C + 0.001 * F], atol=1e-5)
        assert h.visible
        block = data.loads[50:51, 9 * k:9 * k + 9]
        cop = viewer.centre_of_pressure(block[:, :3], block[:, 3:6], block[:, 6:9])[0]
        h = comparison.server.scene.get_handle_by_name(f"/experiment_ground_reactions/{body}")
        measured = np.linalg.norm(block[0, :3])
        assert h.visible == (measured >= 10.0)
        if h.visible:
            np.testing.assert_allclose(h.points[0], [cop + OFFSET, cop + OFFSET +
                                                     0.001 * block[0, :3]], atol=1e-5)
            assert tuple(np.ravel(h.colors)[:3]) == viewer.EXPERIMENT_FORCE_COLOR
    assert sum(comparison.server.scene.get_handle_by_name(
        f"/experiment_ground_reactions/{b}").visible for b in result.load_bodies) >= 1


def test_comparison_colours_muscles_by_predicted_activation(comparison):
    comparison.set_time(0.25)  # node 5: activations 0.25, 0.75, 0.5
    sk = comparison.skeletons["prediction"]
    assert comparison.skeletons["experiment"].muscle_handle is None
    counts = [max(len(p) - 1, 0) for p in sk.muscle_paths[sk.shown]]
    names = comparison.geometry.muscles
    cols = sk.muscle_handle.colors
    for muscle, a in zip(MUSCLES + ["tibant_r", "glmax1_l"], [0.25, 0.75, 0.5, None, None]):
        start = sum(counts[: names.index(muscle)])
        expected = viewer.MUSCLE_UNLISTED_COLOR if a is None else tuple(viewer.activation_colors(a))
        assert tuple(cols[start, 0]) == tuple(expected), muscle


def test_results_folder_against_its_tracked_targets(tmp_path, prediction):
    """From a saved results folder; without an experiment, the targets the result
    tracked (here the measured cycle at the nodes) are drawn, with their reactions."""
    result, known = prediction
    result.save(tmp_path / "tracking")
    v = viewer.compare_motions(tmp_path / "tracking", port=_free_port(), gui=False)
    try:
        data = known["data"]
        v.set_time(0.25)
        # the targets are free coordinates: locked ones at their defaults, coupled ones
        # from their couplers (as the optimization saw them)
        tm = known["model"]
        _frames_match(v.skeletons["experiment"], tm.full(tm.free_from_full(data.coordinates[25:26]))[0])
        _frames_match(v.skeletons["prediction"], known["model"].full(result.coordinates[5])[0])
        block = data.loads[25:26, 9:18]  # right foot
        cop = viewer.centre_of_pressure(block[:, :3], block[:, 3:6], block[:, 6:9])[0]
        h = v.server.scene.get_handle_by_name("/experiment_ground_reactions/calcn_r")
        np.testing.assert_allclose(h.points[0, 0], cop, atol=1e-5)
    finally:
        v.close()
    # a torque-driven result (no activations) is drawn without muscle lines by default
    from nmsm import ocp

    fields = {k: getattr(result, k) for k in ocp.TrackingResult.__dataclass_fields__}
    torque_driven = ocp.TrackingResult(**fields)
    v = viewer.compare_motions(torque_driven, port=_free_port(), gui=False)
    try:
        assert all(sk.muscle_handle is None for sk in v.skeletons.values())
        assert v.comparison["prediction"].activations is None
    finally:
        v.close()
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty.*result\.json"):
        viewer.compare_motions(tmp_path / "empty")


def test_experiment_from_motion_and_ground_reaction_files(prediction):
    """The measured cycle as files: the IK motion's frames and the arrows at the centre
    of pressure computed from the file's moments about its fixed point."""
    result, known = prediction
    subject = datasets.uf_subject_3()
    v = viewer.compare_motions(result, subject / "preprocessed/IKData/gait_1.sto",
                               experiment_ground_reactions=subject / "preprocessed/GRFData/gait_1.sto",
                               port=_free_port(), gui=False, muscles=False)
    try:
        data = known["data"]  # read from the same files
        assert v.skeletons["prediction"].muscle_handle is None
        for phase, frame in ((0.5, 50), (0.2, 20)):
            v.set_time(phase)
            _frames_match(v.skeletons["experiment"], data.coordinates[frame])
            block = data.loads[frame:frame + 1, 9:18]  # ground_force_2 -> calcn_r
            cop = viewer.centre_of_pressure(block[:, :3], block[:, 3:6], block[:, 6:9])[0]
            h = v.server.scene.get_handle_by_name("/experiment_ground_reactions/ground_force_2")
            assert h.visible
            np.testing.assert_allclose(h.points[0], [cop, cop + 1e-3 * block[0, :3]], atol=1e-5)
        assert v.comparison["experiment"].duration == pytest.approx(1.1)
    finally:
        v.close()


def test_another_result_as_the_experiment(prediction):
    """E.g. a verification against the tracking it must reproduce: the second result is
    drawn along its own solution (here the same cubic, so both models coincide)."""
    result, known = prediction
    v = viewer.compare_motions(result, result, experiment_label="tracking", port=_free_port(),
                               gui=False, muscles=False)
    try:
        assert set(v.skeletons) == {"prediction", "tracking"}
        c0, c1, c2, c3 = known["coefficients"]
        v.set_time(0.33)
        q = known["model"].full(c0 + c1 * 0.33 + c2 * 0.33 ** 2 + c3 * 0.33 ** 3)[0]
        _frames_match(v.skeletons["tracking"], q)
        h = v.server.scene.get_handle_by_name("/tracking_ground_reactions/calcn_r")
        assert tuple(np.ravel(h.colors)[:3]) == viewer.EXPERIMENT_FORCE_COLOR
    finally:
        v.close()


def test_comparison_recording_holds_both_models(comparison, tmp_path):
    payload = _decode(comparison.record(n_frames=11))
    meshes = [m for _, m in payload["messages"] if m.get("type") == "MeshMessage"]
    assert len(meshes) == 2 * len(comparison.geometry.meshes)
    for name in ("prediction", "experiment"):
        root = comparison.skeletons[name].root
        moves = {round(t, 6) for t, m in payload["messages"]
                 if m.get("type") == "SetPositionMessage" and m.get("name") == root + "/femur_r"}
        assert len(moves) >= 10, name  # the femur moves in (almost) every frame
    arrows = [m for _, m in payload["messages"] if "ground_reactions/" in m.get("name", "")]
    assert arrows
    path = comparison.save_html(tmp_path / "comparison.html", n_frames=11)
    assert path.stat().st_size > 500_000


def test_cli_view_result_writes_the_animation(tmp_path, prediction):
    result, _ = prediction
    result.save(tmp_path / "tracking")
    subject = datasets.uf_subject_3()
    out = tmp_path / "tracking.html"
    proc = subprocess.run(
        [sys.executable, "-m", "nmsm.cli", "view", "--result", str(tmp_path / "tracking"),
         "--experiment", str(subject / "preprocessed/IKData/gait_1.sto"),
         "--experiment-grf", str(subject / "preprocessed/GRFData/gait_1.sto"),
         "--offset", "0.8", "--frames", "5", "--port", str(_free_port()), "--html", str(out)],
        capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out}" in proc.stdout
    payload = _decode(out.read_text())
    names = {m.get("name", "") for _, m in payload["messages"]}
    assert "/model/pelvis" in names and "/experiment/pelvis" in names  # prediction, experiment
    # the file's forces are named by their columns; both feet are drawn
    assert {"/experiment_ground_reactions/ground_force_1",
            "/experiment_ground_reactions/ground_force_2"} <= names

