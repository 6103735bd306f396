"""OpenSim worker tasks for :mod:`nmsm.viewer` (runs in the OpenSim worker; never imports casadi).

:func:`scene_description` (what to draw, relative to each body), :func:`muscle_paths`
(path points in ground per pose) and :func:`load_mesh` (OpenSim's mesh reader); the
placement oracle is :func:`nmsm._opensim.oracles.viewer.geometry_vertices_in_ground`.
Everything returned is plain data: names, numbers, lists and numpy arrays, lengths in m.
Transforms are 4x4 homogeneous matrices.
"""
from __future__ import annotations

import os

import numpy as np
import opensim

from ..errors import ModelError
from .core import load, named_components, pose_setter, transform_matrix, vec3

#: Geometry classes the viewer can draw without a mesh file
_PRIMITIVES = {"Sphere", "Brick", "Cylinder", "Ellipsoid", "Cone"}


def resolve_mesh_file(model_path, mesh_file):
    """Where OpenSim would find ``mesh_file``: absolute path, the model's folder, or its
    ``Geometry`` folder (also ``../Geometry``). Returns None when the file is nowhere."""
    folder = os.path.dirname(os.path.abspath(model_path))
    candidates = [mesh_file] if os.path.isabs(mesh_file) else [
        os.path.join(folder, mesh_file),
        os.path.join(folder, "Geometry", mesh_file),
        os.path.join(folder, "..", "Geometry", mesh_file),
    ]
    for c in candidates:
        if os.path.isfile(c):
            return os.path.normpath(c)
    return None


def scene_description(path):
    """What a viewer needs to draw a model, all relative to each geometry's base body.

    Returns a dict with ``bodies`` (names, body-set order), ``geometry`` (one dict per
    attached Mesh or primitive: ``body``, ``name``, ``kind``, ``mesh_file``, ``file``
    (resolved path or None), ``scale_factors``, ``transform`` (4x4, geometry frame in its
    base body, m), ``color`` (RGB 0-1), ``opacity``, ``visible``, primitive ``size``),
    ``joints`` (name, parent/child base body and 4x4 frame offsets), ``markers`` (name,
    body, location in body, m), ``muscles`` (names) and ``contact`` (contact spheres:
    body, location in body, radius in m).
    """
    model, state = load(path)
    bset = model.getBodySet()
    bodies = [bset.get(i).getName() for i in range(bset.getSize())]
    geometry = []
    for comp in model.getComponentsList():
        cls = comp.getConcreteClassName()
        if cls != "Mesh" and cls not in _PRIMITIVES:
            continue
        g = opensim.Geometry.safeDownCast(comp)
        frame = g.getFrame()
        appearance = g.get_Appearance()
        item = dict(
            name=comp.getAbsolutePathString(),
            kind=cls.lower(),
            body=frame.findBaseFrame().getName(),
            transform=transform_matrix(frame.findTransformInBaseFrame()),
            scale_factors=vec3(g.get_scale_factors()),
            color=vec3(appearance.get_color()),
            opacity=float(appearance.get_opacity()),
            visible=bool(appearance.get_visible()),
            mesh_file=None,
            file=None,
            size=None,
        )
        if cls == "Mesh":
            mesh_file = opensim.Mesh.safeDownCast(comp).get_mesh_file()
            item["mesh_file"] = mesh_file
            item["file"] = resolve_mesh_file(path, mesh_file)
        elif cls == "Sphere":
            item["size"] = [opensim.Sphere.safeDownCast(comp).get_radius()]
        elif cls == "Brick":
            item["size"] = vec3(opensim.Brick.safeDownCast(comp).get_half_lengths())
        elif cls == "Cylinder":
            c = opensim.Cylinder.safeDownCast(comp)
            item["size"] = [c.get_radius(), c.get_half_height()]
        elif cls == "Ellipsoid":
            item["size"] = vec3(opensim.Ellipsoid.safeDownCast(comp).get_radii())
        elif cls == "Cone":
            c = opensim.Cone.safeDownCast(comp)
            item["size"] = [c.get_base_radius(), c.get_height()]
        geometry.append(item)
    joints = []
    jset = model.getJointSet()
    for i in range(jset.getSize()):
        j = jset.get(i)
        parent, child = j.getParentFrame(), j.getChildFrame()
        joints.append(
            dict(
                name=j.getName(),
                parent_body=parent.findBaseFrame().getName(),
                parent_transform=transform_matrix(parent.findTransformInBaseFrame()),
                child_body=child.findBaseFrame().getName(),
                child_transform=transform_matrix(child.findTransformInBaseFrame()),
            )
        )
    markers = []
    mset = model.getMarkerSet()
    for i in range(mset.getSize()):
        m = mset.get(i)
        frame = m.getParentFrame()
        T = transform_matrix(frame.findTransformInBaseFrame())
        loc = T[:3, :3] @ np.array(vec3(m.get_location())) + T[:3, 3]
        markers.append(dict(name=m.getName(), body=frame.findBaseFrame().getName(),
                            location=loc.tolist()))
    contact = []
    cset = model.getContactGeometrySet()
    for i in range(cset.getSize()):
        c = cset.get(i)
        if c.getConcreteClassName() != "ContactSphere":
            continue
        sphere = opensim.ContactSphere.safeDownCast(c)
        frame = sphere.getFrame()
        T = transform_matrix(frame.findTransformInBaseFrame())
        loc = T[:3, :3] @ np.array(vec3(sphere.get_location())) + T[:3, 3]
        contact.append(dict(name=c.getName(), body=frame.findBaseFrame().getName(),
                            location=loc.tolist(), radius=sphere.get_radius()))
    mus = model.getMuscles()
    return dict(
        path=os.path.abspath(str(path)),
        bodies=bodies,
        geometry=geometry,
        joints=joints,
        markers=markers,
        muscles=[mus.get(i).getName() for i in range(mus.getSize())],
        contact=contact,
    )


def muscle_paths(path, q, muscle_names=None):
    """Muscle path points in ground for each pose.

    Returns a list (one entry per pose) of lists (one per muscle) of (n_points, 3) arrays
    in m: the active path points in order, wrap tangent points included.
    """
    model, state = load(path)
    _, set_pose = pose_setter(model)
    paths = []
    for muscle in named_components(path, model.getMuscles(), muscle_names, "muscle"):
        gp = opensim.GeometryPath.safeDownCast(muscle.getPath())
        if gp is None:
            raise ModelError(f"{path}: muscle '{muscle.getName()}' has no GeometryPath "
                             "(cannot draw it)")
        paths.append(gp)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    out = []
    for row in q:
        set_pose(state, row)
        model.realizePosition(state)
        frame = []
        for gp in paths:
            cp = gp.getCurrentPath(state)
            pts = np.empty((cp.getSize(), 3))
            for k in range(cp.getSize()):
                pts[k] = vec3(cp.get(k).getLocationInGround(state))
            frame.append(pts)
        out.append(frame)
    return out


def load_mesh(file):
    """A mesh file read with OpenSim's ``PolygonalMesh.loadFile`` (.vtp, .stl, .obj).

    Returns ``(vertices (n, 3) in file units, faces (m, 3) int)``; polygons are split into
    triangle fans around their first vertex.
    """
    if not os.path.isfile(file):
        raise ModelError(f"{file}: mesh file not found")
    mesh = opensim.PolygonalMesh()
    try:
        mesh.loadFile(str(file))
    except Exception as exc:
        raise ModelError(f"{file}: OpenSim could not read the mesh: {exc}") from None
    vertices = np.array([vec3(mesh.getVertexPosition(i)) for i in range(mesh.getNumVertices())])
    faces = []
    for f in range(mesh.getNumFaces()):
        idx = [mesh.getFaceVertex(f, k) for k in range(mesh.getNumVerticesForFace(f))]
        faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return vertices, np.array(faces, dtype=np.int64).reshape(-1, 3)
