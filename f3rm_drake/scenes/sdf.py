"""Writes scene objects as SDFormat models (glTF visuals, primitive collisions) and
the scene as Drake model directives (no Drake import).

Every object is one link ``body_link``; each part is one visual named after
the part (so ``add_scene`` can give it the part's render label) and
collision pieces named ``<part>_collision_<i>``. Mesh URIs are relative to
the SDF file and the directives use ``package://f3rm_scene/...``, so a scene
directory can be moved or copied (the loader maps ``f3rm_scene`` to it).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from f3rm_drake.io import atomic_write_bytes
from f3rm_drake.scenes.objects import SceneObject
from f3rm_drake.scenes.shapes import Part, Primitive, primitives_mesh, rot_x, transform

SCENE_PACKAGE = "f3rm_scene"
BODY_LINK = "body_link"
#: glTF is y-up; Drake turns it z-up, so meshes are stored rotated by -90 deg about x.
_GLTF_FROM_DRAKE = transform(rot_x(-0.5 * np.pi))
#: Surface normals are smoothed across edges flatter than this (radians).
SMOOTH_ANGLE = np.deg2rad(35.0)
#: Contact parameters of every object collision piece.
FRICTION = (0.9, 0.8)
POINT_CONTACT_STIFFNESS = 2.0e4
#: Object pieces are rigid hydroelastic: against the compliant table the contact is a smooth
#: pressure patch (point contact chatters on flat faces); object-object contact uses points.
HYDRO_RESOLUTION = 0.01
SOFT_MODULUS = 1e7


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def pose_xyzrpy(X: np.ndarray) -> tuple[list[float], list[float]]:
    """(translation, roll-pitch-yaw in radians) of a 4x4, Drake's RollPitchYaw convention."""
    with warnings.catch_warnings():  # gimbal lock (pitch +-90 deg) still round-trips exactly
        warnings.simplefilter("ignore", UserWarning)
        rpy = Rotation.from_matrix(X[:3, :3]).as_euler("xyz")
    return [float(v) for v in X[:3, 3]], [float(v) for v in rpy]


def _sdf_pose(X: np.ndarray) -> str:
    xyz, rpy = pose_xyzrpy(X)
    return f"<pose>{_fmt(xyz)} {_fmt(rpy)}</pose>"


def gltf_bytes(part: Part) -> bytes:
    """One self-contained glTF (embedded buffer) of a part's mesh with its PBR look."""
    mesh = trimesh.graph.smooth_shade(part.mesh, angle=SMOOTH_ANGLE)  # sharp profile edges stay sharp
    mesh.apply_transform(_GLTF_FROM_DRAKE)
    mesh.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
        baseColorFactor=[float(c) for c in part.rgba], roughnessFactor=float(part.roughness),
        metallicFactor=float(part.metallic)))
    return trimesh.exchange.gltf.export_gltf(trimesh.Scene(mesh), embed_buffers=True)["model.gltf"]


def _geometry_xml(prim: Primitive) -> str:
    s = prim.size
    if prim.kind == "box":
        return f"<box><size>{_fmt(s)}</size></box>"
    if prim.kind == "cylinder":
        return f"<cylinder><radius>{s[0]:.6g}</radius><length>{s[1]:.6g}</length></cylinder>"
    if prim.kind == "sphere":
        return f"<sphere><radius>{s[0]:.6g}</radius></sphere>"
    return f"<drake:ellipsoid><a>{s[0]:.6g}</a><b>{s[1]:.6g}</b><c>{s[2]:.6g}</c></drake:ellipsoid>"


def _contact(obj: SceneObject, prim: Primitive) -> str:
    """Welded objects are soft (like the table), so free rigid pieces resting on them get smooth
    hydroelastic contact; smooth spheres / ellipsoids use point contact; the rest is rigid."""
    if obj.welded:
        return "soft"
    return "point" if prim.kind in ("sphere", "ellipsoid") else "rigid"


def _proximity(contact: str) -> str:
    """Contact properties: "rigid" hydroelastic (flat-faced pieces against the soft table), "point"
    (smooth spheres / ellipsoids: a unique contact point, where a tessellated hydroelastic
    sphere would roll) or "soft" hydroelastic (welded objects, drake_models tetrahedral meshes)."""
    model = {"rigid": f"<drake:rigid_hydroelastic/><drake:mesh_resolution_hint>{HYDRO_RESOLUTION}"
                      f"</drake:mesh_resolution_hint>",
             "point": "",
             "soft": f"<drake:compliant_hydroelastic/><drake:hydroelastic_modulus>{SOFT_MODULUS:g}"
                     f"</drake:hydroelastic_modulus><drake:mesh_resolution_hint>{HYDRO_RESOLUTION}"
                     f"</drake:mesh_resolution_hint>"}[contact]
    return (f"<drake:proximity_properties>{model}<drake:mu_dynamic>{FRICTION[1]}</drake:mu_dynamic>"
            f"<drake:mu_static>{FRICTION[0]}</drake:mu_static>"
            f"<drake:point_contact_stiffness>{POINT_CONTACT_STIFFNESS:g}</drake:point_contact_stiffness>"
            f"<drake:hunt_crossley_dissipation>5</drake:hunt_crossley_dissipation></drake:proximity_properties>")


def inertia(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """(centre of mass in O, 3x3 rotational inertia about it) for the object's mass, from its pieces."""
    solid = primitives_mesh(obj.collision_primitives())
    solid.density = obj.mass / solid.volume
    com = np.asarray(solid.center_mass)
    I = np.asarray(solid.moment_inertia)
    return com, 0.5 * (I + I.T)


def object_sdf(obj: SceneObject, mesh_files: dict[str, str]) -> str:
    """SDFormat text of one object (one link, a visual per part, primitive collisions)."""
    com, I = inertia(obj)
    lines = ['<?xml version="1.0"?>', '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">',
             f'  <model name="{obj.name}">', f'    <link name="{BODY_LINK}">', "      <inertial>",
             f"        <pose>{_fmt(com)} 0 0 0</pose>", f"        <mass>{obj.mass:.6g}</mass>",
             f"        <inertia><ixx>{I[0, 0]:.6g}</ixx><ixy>{I[0, 1]:.6g}</ixy><ixz>{I[0, 2]:.6g}</ixz>"
             f"<iyy>{I[1, 1]:.6g}</iyy><iyz>{I[1, 2]:.6g}</iyz><izz>{I[2, 2]:.6g}</izz></inertia>",
             "      </inertial>"]
    for part in obj.parts:
        uri = part.mesh_url or mesh_files[part.name]
        lines.append(f'      <visual name="{part.name}"><geometry><mesh><uri>{uri}</uri></mesh></geometry></visual>')
        for i, prim in enumerate(part.collision):
            lines.append(f'      <collision name="{part.name}_collision_{i}">{_sdf_pose(prim.X)}'
                         f"<geometry>{_geometry_xml(prim)}</geometry>"
                         f"{_proximity(_contact(obj, prim))}</collision>")
        for i, url in enumerate(part.collision_urls):
            if url.endswith(".vtk"):  # a tetrahedral mesh: soft (compliant) hydroelastic, as drake_models has it
                lines.append(f'      <collision name="{part.name}_collision_{i}"><geometry><mesh><uri>{url}</uri>'
                             f"</mesh></geometry>{_proximity('soft')}</collision>")
            else:
                lines.append(f'      <collision name="{part.name}_collision_{i}"><geometry><mesh><uri>{url}</uri>'
                             f"<drake:declare_convex/></mesh></geometry>{_proximity('rigid')}</collision>")
    lines += ["    </link>", "  </model>", "</sdf>", ""]
    return "\n".join(lines)


def write_object(obj: SceneObject, scene_dir: Path) -> str:
    """Writes ``<scene_dir>/<name>/`` (SDF + glTF meshes); returns the model's package URL."""
    folder = Path(scene_dir) / obj.name
    mesh_files = {}
    for part in obj.parts:
        if part.mesh_url is None:
            mesh_files[part.name] = f"{part.name}.gltf"
            atomic_write_bytes(folder / mesh_files[part.name], gltf_bytes(part))
    atomic_write_bytes(folder / f"{obj.name}.sdf", object_sdf(obj, mesh_files).encode())
    return f"package://{SCENE_PACKAGE}/{obj.name}/{obj.name}.sdf"


def _yaml_pose(X: np.ndarray, indent: str) -> str:
    xyz, rpy = pose_xyzrpy(X)
    deg = np.rad2deg(rpy)
    return (f"{indent}translation: [{', '.join(f'{v:.6f}' for v in xyz)}]\n"
            f"{indent}rotation: !Rpy {{deg: [{', '.join(f'{v:.5f}' for v in deg)}]}}\n")


def rounded_pose(X: np.ndarray) -> np.ndarray:
    """The pose exactly as the directives store it (micrometres, 1e-5 degrees)."""
    xyz, rpy = pose_xyzrpy(X)
    xyz = np.round(xyz, 6)
    deg = np.round(np.rad2deg(rpy), 5)
    return transform(Rotation.from_euler("xyz", np.deg2rad(deg)).as_matrix(), xyz)


def directives_yaml(objects: list[SceneObject], urls: list[str], poses: list[np.ndarray], header: str) -> str:
    """Drake model directives: free bodies at ``poses``, welded objects welded to the world."""
    out = [f"# {line}\n" for line in header.splitlines()] + ["directives:\n"]
    for obj, url, X in zip(objects, urls, poses):
        out.append(f"- add_model:\n    name: {obj.name}\n    file: {url}\n")
        if obj.welded:
            out.append(f"- add_weld:\n    parent: world\n    child: {obj.name}::{BODY_LINK}\n    X_PC:\n")
            out.append(_yaml_pose(X, "      "))
        else:
            out.append(f"    default_free_body_pose:\n      {BODY_LINK}:\n        base_frame: world\n")
            out.append(_yaml_pose(X, "        "))
    return "".join(out)
