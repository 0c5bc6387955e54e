"""Geometry building blocks for scene objects (numpy + trimesh, no Drake).

Every object is one rigid body made of *parts*. A part has a visual mesh
(in the object frame O, with a PBR colour / roughness / metalness look) and
collision pieces that are Drake primitives (boxes, cylinders, spheres,
ellipsoids), so contact is exact and fast: a mug wall is a ring of boxes, a
handle a chain of boxes.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import trimesh

#: Collision primitive kinds and the meaning of ``Primitive.size``.
PRIMITIVE_SIZES = {"box": "x y z", "cylinder": "radius length", "sphere": "radius",
                   "ellipsoid": "a b c"}


def transform(R: np.ndarray | None = None, p: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 rigid transform from a rotation matrix and a translation."""
    X = np.eye(4)
    if R is not None:
        X[:3, :3] = R
    X[:3, 3] = p
    return X


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def gripper_pose(approach: np.ndarray, opening: np.ndarray, p: np.ndarray) -> np.ndarray:
    """X_WG of the gripper frame G (z = approach, y = finger opening axis) at ``p``."""
    z = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(opening, float) - np.dot(opening, z) * z
    y /= np.linalg.norm(y)
    return transform(np.column_stack([np.cross(y, z), y, z]), p)


@dataclasses.dataclass(frozen=True)
class Primitive:
    """A convex collision piece: ``kind`` in PRIMITIVE_SIZES, pose ``X`` in the object frame."""

    kind: str
    size: tuple[float, ...]
    X: np.ndarray

    def mesh(self) -> trimesh.Trimesh:
        """A closed triangle mesh of the piece in the object frame."""
        if self.kind == "box":
            m = trimesh.creation.box(extents=self.size)
        elif self.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=self.size[0], height=self.size[1], sections=32)
        elif self.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=3, radius=self.size[0])
        elif self.kind == "ellipsoid":
            m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
            m.apply_scale(self.size)
        else:
            raise ValueError(f"unknown primitive kind {self.kind!r}; valid: {sorted(PRIMITIVE_SIZES)}")
        m.apply_transform(self.X)
        return m


def moved(prims: Sequence[Primitive], X: np.ndarray) -> list[Primitive]:
    """The primitives re-posed by ``X`` (left-multiplied)."""
    return [Primitive(p.kind, p.size, X @ p.X) for p in prims]


@dataclasses.dataclass
class Part:
    """One labelled part of an object: visual mesh + look + collision pieces.

    ``mesh_url`` (a ``package://`` visual mesh, e.g. from drake_models) replaces
    ``mesh``; ``collision_urls`` add mesh collision geometry (convex in Drake).
    """

    name: str
    description: str
    category: str
    mesh: trimesh.Trimesh | None
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    roughness: float = 0.5
    metallic: float = 0.0
    collision: list[Primitive] = dataclasses.field(default_factory=list)
    mesh_url: str | None = None
    collision_urls: list[str] = dataclasses.field(default_factory=list)


def box(size: Sequence[float], p: Sequence[float] = (0, 0, 0), R: np.ndarray | None = None) -> Primitive:
    return Primitive("box", tuple(float(s) for s in size), transform(R, p))


def cylinder(radius: float, length: float, p: Sequence[float] = (0, 0, 0),
             R: np.ndarray | None = None) -> Primitive:
    return Primitive("cylinder", (float(radius), float(length)), transform(R, p))


def sphere(radius: float, p: Sequence[float] = (0, 0, 0)) -> Primitive:
    return Primitive("sphere", (float(radius),), transform(None, p))


def ellipsoid(radii: Sequence[float], p: Sequence[float] = (0, 0, 0),
              R: np.ndarray | None = None) -> Primitive:
    return Primitive("ellipsoid", tuple(float(r) for r in radii), transform(R, p))


def ring_of_boxes(r_in_bottom: float, r_out_bottom: float, z0: float, z1: float, n: int = 16,
                  r_in_top: float | None = None, r_out_top: float | None = None,
                  phase: float = 0.0) -> list[Primitive]:
    """A (possibly tapered) tube wall between z0 and z1 as ``n`` overlapping boxes."""
    r_in_top = r_in_bottom if r_in_top is None else r_in_top
    r_out_top = r_out_bottom if r_out_top is None else r_out_top
    r_mid_b, r_mid_t = 0.5 * (r_in_bottom + r_out_bottom), 0.5 * (r_in_top + r_out_top)
    thickness = 0.5 * ((r_out_bottom - r_in_bottom) + (r_out_top - r_in_top))
    dz = z1 - z0
    tilt = np.arctan2(r_mid_t - r_mid_b, dz)  # outward lean of the wall
    slant = np.hypot(dz, r_mid_t - r_mid_b)
    width = 2.0 * max(r_out_bottom, r_out_top) * np.tan(np.pi / n) * 1.02
    r_mid = 0.5 * (r_mid_b + r_mid_t)
    pieces = []
    for i in range(n):
        a = phase + 2.0 * np.pi * i / n
        R = rot_z(a) @ rot_y(tilt)
        pieces.append(box((thickness, width, slant), (r_mid * np.cos(a), r_mid * np.sin(a), z0 + 0.5 * dz), R))
    return pieces


def revolve(profile: Sequence[Sequence[float]], sections: int = 48) -> trimesh.Trimesh:
    """Closed surface of revolution about z from a closed (radius, z) profile polyline."""
    profile = np.asarray(profile, dtype=float)
    mesh = trimesh.creation.revolve(profile, sections=sections)
    mesh.merge_vertices()
    return mesh


def sweep(points: np.ndarray, section: np.ndarray) -> trimesh.Trimesh:
    """A bar swept along a polyline in the xz plane with a (k, 2) cross-section (x: in-plane normal, y).

    Corners are mitred (the section is stretched by 1/cos of half the turn) and
    both ends are capped, so the mesh is closed.
    """
    points = np.asarray(points, dtype=float)
    section = np.asarray(section, dtype=float)
    y = np.array([0.0, 1.0, 0.0])
    d = np.diff(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tangents = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    miter = np.ones(len(points))
    miter[1:-1] = 1.0 / np.maximum(np.einsum("ij,ij->i", d[:-1], tangents[1:-1]), 0.3)
    rings = []
    for p, t, m in zip(points, tangents, miter):
        x = np.cross(y, t)
        rings.append(p + np.outer(section[:, 0] * m, x) + np.outer(section[:, 1], y))
    verts = np.vstack(rings + [points[:1], points[-1:]])
    n, k = len(points), len(section)
    faces = []
    for i in range(n - 1):
        for j in range(k):
            a, b = i * k + j, i * k + (j + 1) % k
            faces += [[a, b, b + k], [a, b + k, a + k]]
    start, end = n * k, n * k + 1
    for j in range(k):
        faces += [[start, (j + 1) % k, j], [end, (n - 1) * k + j, (n - 1) * k + (j + 1) % k]]
    mesh = trimesh.Trimesh(verts, np.array(faces), process=True)
    mesh.fix_normals()
    return mesh


def tube(points: np.ndarray, section: str, radius: float, width: float | None = None,
         ) -> tuple[trimesh.Trimesh, list[Primitive]]:
    """A handle-like bar along a polyline in the xz plane: swept visual mesh and collision boxes.

    ``section`` "round" (radius) or "flat" (2 radius in the plane x ``width`` across it).
    """
    points = np.asarray(points, dtype=float)
    width = 2.0 * radius if width is None else width
    if section == "round":
        a = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
        outline = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    else:
        outline = np.array([[radius, 0.5 * width], [-radius, 0.5 * width], [-radius, -0.5 * width],
                            [radius, -0.5 * width]])
    prims = []
    for a, b in zip(points[:-1], points[1:]):
        length = float(np.linalg.norm(b - a))
        z = (b - a) / length
        y = np.array([0.0, 1.0, 0.0])
        prims.append(box((2.0 * radius, width, length + radius), 0.5 * (a + b), np.column_stack([np.cross(y, z), y, z])))
    return sweep(points, outline), prims


def hex_prism(circumradius: float, z0: float, z1: float) -> tuple[trimesh.Trimesh, list[Primitive]]:
    """A hexagonal prism along z (visual) and three boxes whose union has it as its hull (collision).

    Its flats face +-x (and +-60 deg), so lying on +x it rests on a flat.
    """
    a = np.deg2rad(30 + 60 * np.arange(6))
    ring = np.stack([circumradius * np.cos(a), circumradius * np.sin(a)], 1)
    pts = np.vstack([np.c_[ring, np.full(6, z0)], np.c_[ring, np.full(6, z1)]])
    mesh = trimesh.convex.convex_hull(pts)
    size = (2 * circumradius * np.cos(np.pi / 6), circumradius, z1 - z0)
    mid = (0, 0, 0.5 * (z0 + z1))
    prims = [box(size, mid, rot_z(k * np.pi / 3)) for k in range(3)]
    return mesh, prims


def primitives_mesh(prims: Sequence[Primitive]) -> trimesh.Trimesh:
    """All pieces concatenated into one mesh (for hulls, bounds and mass)."""
    return trimesh.util.concatenate([p.mesh() for p in prims])
