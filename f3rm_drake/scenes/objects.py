"""Procedural scene objects for the paper's tasks and distractors (numpy + trimesh).

Each ``make_*`` function takes a numpy Generator (and for task objects an
optional demo index) and returns a :class:`SceneObject` in its object frame O:
origin at the centre of its footprint on the table (z = 0 the table plane
when resting upright), z up. Task poses are X_WG gripper poses (frame G of
``f3rm_drake.frames``) computed from the settled object pose X_WO.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import trimesh

from f3rm_drake.scenes.looks import choice, look
from f3rm_drake.scenes.shapes import (
    Part,
    Primitive,
    box,
    cylinder,
    ellipsoid,
    gripper_pose,
    primitives_mesh,
    revolve,
    ring_of_boxes,
    rot_x,
    rot_y,
    sphere,
    transform,
    tube,
)

DOWN = np.array([0.0, 0.0, -1.0])
UP = np.array([0.0, 0.0, 1.0])
#: How far below a rim top the fingertip centre pinches a wall.
RIM_GRASP_DEPTH = 0.008


def _no_poses(X_WO: np.ndarray) -> dict[str, list[np.ndarray]]:
    return {}


@dataclasses.dataclass
class SceneObject:
    """A rigid object made of labelled parts (see ``f3rm_drake.scenes.shapes.Part``).

    ``rest`` lists resting rotations R_WO (before a random yaw); ``welded``
    objects (racks, holders) are fixed to the world; ``layout`` replaces the
    collision primitives for footprint / rest-height computations when the
    collision geometry is a mesh (drake_models items).
    """

    category: str
    description: str
    attributes: dict
    parts: list[Part]
    mass: float
    rest: list[np.ndarray] = dataclasses.field(default_factory=lambda: [np.eye(3)])
    frames_O: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    task_poses: Callable[[np.ndarray], dict[str, list[np.ndarray]]] = _no_poses
    welded: bool = False
    dims: dict = dataclasses.field(default_factory=dict)
    layout: list[Primitive] | None = None
    name: str = ""

    def collision_primitives(self) -> list[Primitive]:
        """The pieces used for layout: ``layout`` or all parts' collision primitives."""
        if self.layout is not None:
            return list(self.layout)
        return [p for part in self.parts for p in part.collision]

    def hull(self) -> trimesh.Trimesh:
        """Convex hull of the collision pieces in O."""
        return primitives_mesh(self.collision_primitives()).convex_hull


def size_word(volume_litres: float, small: float, large: float) -> str:
    """'small' / 'medium' / 'large' from a bounding volume and two thresholds."""
    return "small" if volume_litres < small else "large" if volume_litres > large else "medium"


def _horizontal(v: np.ndarray) -> np.ndarray:
    v = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


# ----------------------------------------------------------------------------- mugs
#: The two demo mugs (the paper demonstrates on a red and a white mug).
DEMO_MUGS = (
    dict(color="red", material="ceramic", radius=0.040, height=0.092, handle="round",
         section="round", reach=0.027, half_span=0.028),
    dict(color="white", material="ceramic", radius=0.043, height=0.100, handle="round",
         section="round", reach=0.028, half_span=0.030),
)
MUG_COLORS = ("red", "white", "blue", "green", "yellow", "black", "orange", "purple", "pink", "teal")
MUG_MATERIALS = ("ceramic", "ceramic", "plastic", "metal", "glass")


def sample_mug_params(rng: np.random.Generator) -> dict:
    """Random mug parameters: radius, height, handle shape and section, colour, material."""
    material = choice(rng, MUG_MATERIALS)
    color = "silver" if material == "metal" and rng.random() < 0.6 else choice(rng, MUG_COLORS)
    radius = float(rng.uniform(0.033, 0.048))
    height = float(rng.uniform(0.075, 0.112))
    return dict(color=color, material=material, radius=radius, height=height,
                handle=choice(rng, ("round", "square", "tall")),
                section=choice(rng, ("round", "flat")),
                reach=float(rng.uniform(0.022, 0.032)),
                half_span=float(rng.uniform(0.018, min(0.034, 0.5 * height - 0.018))))


def _handle_path(shape: str, r_attach: float, reach: float, zc: float, a: float) -> np.ndarray:
    """Centre line of a mug handle in the xz plane, from the top attachment to the bottom one."""
    x_out = r_attach + reach
    if shape == "square":
        return np.array([[r_attach, 0, zc + a], [x_out, 0, zc + a], [x_out, 0, zc - a], [r_attach, 0, zc - a]])
    if shape == "tall":  # a D: straight top and bottom, a flat-ish outer side
        t = np.linspace(0.5 * np.pi, -0.5 * np.pi, 9)
        arc = np.stack([x_out - 0.45 * reach + 0.45 * reach * np.cos(t), np.zeros_like(t), zc + a * np.sin(t)], 1)
        return np.vstack([[[r_attach, 0, zc + a]], arc, [[r_attach, 0, zc - a]]])
    t = np.linspace(0.0, np.pi, 11)  # round: half ellipse
    return np.stack([r_attach + reach * np.sin(t), np.zeros_like(t), zc + a * np.cos(t)], 1)


def make_mug(rng: np.random.Generator, demo: int | None = None) -> SceneObject:
    """A mug: body (wall + bottom), lip (top band of the wall) and handle, each its own part."""
    p = dict(DEMO_MUGS[demo % len(DEMO_MUGS)]) if demo is not None else sample_mug_params(rng)
    r, h = p["radius"], p["height"]
    t, bottom, lip_h = 0.005, 0.008, 0.016
    desc = f"a {p['color']} {p['material']} mug"
    style = look(p["color"], p["material"])
    body_mesh = revolve([[0, 0], [r, 0], [r, h - lip_h], [r - t, h - lip_h], [r - t, bottom], [0, bottom], [0, 0]])
    body = Part("body", desc, "mug", body_mesh, **style,
                collision=[cylinder(r, bottom, (0, 0, 0.5 * bottom))]
                + ring_of_boxes(r - t, r, bottom, h - lip_h, n=16))
    lip_mesh = revolve([[r - t, h - lip_h], [r, h - lip_h], [r, h], [r - t, h], [r - t, h - lip_h]])
    lip = Part("lip", f"the lip of {desc}", "mug lip", lip_mesh, **style,
               collision=ring_of_boxes(r - t, r, h - lip_h, h, n=16))
    zc = 0.5 * h + 0.004
    a = p["half_span"]
    bar = 0.006 if p["section"] == "round" else 0.0045
    width = 2 * bar if p["section"] == "round" else 0.015
    path = _handle_path(p["handle"], r - 0.5 * t, p["reach"], zc, a)
    handle_mesh, handle_prims = tube(path, p["section"], bar, width)
    handle = Part("handle", f"the handle of {desc}", "mug handle", handle_mesh, **style,
                  collision=handle_prims)
    x_handle = float(path[:, 0].max())
    frames_O = {"rim_center": transform(None, (0, 0, h)),
                "handle_center": transform(None, (x_handle, 0, zc))}

    def task_poses(X_WO: np.ndarray) -> dict[str, list[np.ndarray]]:
        R, o = X_WO[:3, :3], X_WO[:3, 3]
        lip_poses = []
        for phi in np.pi + np.deg2rad([0, 45, -45, 90, -90]):
            radial = R @ np.array([np.cos(phi), np.sin(phi), 0.0])
            p_O = np.array([(r - 0.5 * t) * np.cos(phi), (r - 0.5 * t) * np.sin(phi), h - RIM_GRASP_DEPTH])
            lip_poses.append(gripper_pose(DOWN, radial, o + R @ p_O))
        p_W = o + R @ np.array([x_handle, 0.0, zc])
        outward, side = R @ np.array([1.0, 0, 0]), R @ np.array([0, 1.0, 0])
        handle_poses = [gripper_pose(-outward, side, p_W),
                        gripper_pose(-np.cos(0.5) * outward + np.sin(0.5) * DOWN, side, p_W)]
        return {"mug_lip": lip_poses, "mug_handle": handle_poses}

    volume = np.pi * r * r * h * 1000.0
    return SceneObject("mug", desc, {"color": p["color"], "material": p["material"],
                                     "size": size_word(volume, 0.32, 0.6), "handle": p["handle"]},
                       [body, lip, handle], mass=0.3, frames_O=frames_O, task_poses=task_poses,
                       dims={"radius": r, "height": h, "wall": t, "handle_reach": p["reach"],
                             "handle_center_z": zc})


# ----------------------------------------------------------------------------- distractors
DISTRACTOR_COLORS = ("red", "blue", "green", "yellow", "orange", "purple", "white", "black", "pink", "teal", "brown")


def make_box(rng: np.random.Generator) -> SceneObject:
    """A cardboard box or a wooden / plastic block."""
    material = choice(rng, ("cardboard", "wood", "plastic"))
    color = "brown" if material == "cardboard" else choice(rng, DISTRACTOR_COLORS)
    size = rng.uniform([0.04, 0.04, 0.03], [0.10, 0.09, 0.08])
    noun = "box" if material == "cardboard" else "block"
    desc = f"a {color} {material} {noun}"
    prim = box(size, (0, 0, 0.5 * size[2]))
    part = Part("body", desc, noun, prim.mesh(), **look(color, material), collision=[prim])
    return SceneObject(noun, desc, {"color": color, "material": material,
                                    "size": size_word(float(np.prod(size)) * 1000, 0.12, 0.35)},
                       [part], mass=float(min(0.4, 400 * np.prod(size))))


def make_can(rng: np.random.Generator) -> SceneObject:
    """A metal soda / food can, standing."""
    color = choice(rng, ("red", "blue", "green", "silver", "yellow", "black"))
    r, h = float(rng.uniform(0.026, 0.036)), float(rng.uniform(0.08, 0.12))
    desc = f"a {color} metal can"
    prim = cylinder(r, h, (0, 0, 0.5 * h))
    mesh = revolve([[0, 0], [r, 0], [r, h], [0, h], [0, 0]])
    part = Part("body", desc, "can", mesh, **look(color, "metal"), collision=[prim])
    return SceneObject("can", desc, {"color": color, "material": "metal",
                                     "size": size_word(np.pi * r * r * h * 1000, 0.25, 0.4)}, [part], mass=0.25)


def make_ball(rng: np.random.Generator) -> SceneObject:
    """A rubber or plastic ball."""
    color = choice(rng, DISTRACTOR_COLORS)
    material = choice(rng, ("rubber", "plastic"))
    r = float(rng.uniform(0.025, 0.04))
    desc = f"a {color} {material} ball"
    prim = sphere(r, (0, 0, r))
    part = Part("body", desc, "ball", prim.mesh(), **look(color, material), collision=[prim])
    return SceneObject("ball", desc, {"color": color, "material": material,
                                      "size": "small" if r < 0.032 else "large"}, [part], mass=0.06)
