"""Cups and drying racks (the cup_on_rack task): a cup to pick, a welded rack to hang it on."""

from __future__ import annotations

import numpy as np
import trimesh

from f3rm_drake.scenes.looks import choice, look
from f3rm_drake.scenes.mugs import MUG_COLORS
from f3rm_drake.scenes.objects import DOWN, UP, SceneObject
from f3rm_drake.scenes.shapes import (Part, box, cylinder, gripper_pose, revolve, ring_of_boxes, rot_x, rot_z,
                                      transform)


def _horizontal(v: np.ndarray) -> np.ndarray:
    v = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


DEMO_CUPS = (dict(color="blue", material="plastic", radius=0.028, taper=0.005, height=0.088),
             dict(color="white", material="paper", radius=0.029, taper=0.006, height=0.085))
#: Gap between a peg tip and the inner bottom of a cup hung on it.
PEG_CLEARANCE = 0.003
#: Racks stand at the back of the workspace, long side across it, so they do not block
#: the way to the cup.
RACK_REGION = ((0.58, -0.2), (0.68, 0.2))
#: How far short of the cup axis (along the approach) the side grasp pinches.
CUP_GRASP_OFFSET = 0.012
#: Boxes in a cup wall ring.
CUP_WALL_PIECES = 16
#: Cups stand in front of the rack, not so close to the robot that a level grasp folds the arm.
CUP_REGION = ((0.45, -0.28), (0.55, 0.28))
#: Free room around a cup: its given pick is a side grasp, so the open hand (8 cm between the
#: fingers, 20 cm wide) must pass beside it.
CUP_CLEARANCE = 0.09
#: A raised base (a stand), so a cup hung on a peg is held high enough to reach level.
RACK_BASE_HEIGHT = 0.05


def make_cup(rng: np.random.Generator, demo: int | None = None) -> SceneObject:
    """A tapered cup without handle: body (wall + bottom) and rim parts."""
    if demo is not None:
        p = DEMO_CUPS[demo % len(DEMO_CUPS)]
    else:
        material = choice(rng, ("plastic", "paper", "ceramic", "glass"))
        p = dict(color=choice(rng, MUG_COLORS), material=material, radius=float(rng.uniform(0.024, 0.030)),
                 taper=float(rng.uniform(0.002, 0.007)), height=float(rng.uniform(0.075, 0.095)))
    rt, h = p["radius"], p["height"]
    rb, t, bottom, rim_h = rt - p["taper"], 0.003, 0.006, 0.012
    r_at = lambda z: rb + (rt - rb) * z / h  # noqa: E731 (outer radius at height z)
    desc = f"a {p['color']} {p['material']} cup"
    style = look(p["color"], p["material"])
    zr = h - rim_h
    body_mesh = revolve([[0, 0], [rb, 0], [r_at(zr), zr], [r_at(zr) - t, zr], [rb - t, bottom], [0, bottom], [0, 0]])
    body = Part("body", desc, "cup", body_mesh, **style,
                collision=[cylinder(rb, bottom, (0, 0, 0.5 * bottom))]
                + ring_of_boxes(rb - t, rb, bottom, zr, n=CUP_WALL_PIECES, r_in_top=r_at(zr) - t, r_out_top=r_at(zr)))
    rim_mesh = revolve([[r_at(zr) - t, zr], [r_at(zr), zr], [rt, h], [rt - t, h], [r_at(zr) - t, zr]])
    rim = Part("rim", f"the rim of {desc}", "cup rim", rim_mesh, **style,
               collision=ring_of_boxes(r_at(zr) - t, r_at(zr), zr, h, n=CUP_WALL_PIECES, r_in_top=rt - t, r_out_top=rt))
    z_grasp = 0.8 * h  # just below the rim band: high enough for the wrist to clear the table

    def task_poses(X_WO):
        R, o = X_WO[:3, :3], X_WO[:3, 3]
        p_W = o + R @ np.array([0, 0, z_grasp])
        toward = _horizontal(p_W)  # approach from the robot's side, yawed, level or tilted down
        poses = []
        for yaw, tilt in ((30, 0), (-30, 0), (0, 0), (90, 20), (-90, 20), (0, 50)):  # first: most often reachable
            level = rot_z(np.deg2rad(yaw)) @ toward
            approach = np.cos(np.deg2rad(tilt)) * level + np.sin(np.deg2rad(tilt)) * DOWN
            # The pads pinch a chord short of the axis: the palm (5 cm collision spheres
            # reaching 2.3 cm behind G) then clears the near wall.
            poses.append(gripper_pose(approach, np.cross(UP, level), p_W - CUP_GRASP_OFFSET * approach))
        return {"cup_grasp": poses}

    return SceneObject("cup", desc, {"color": p["color"], "material": p["material"],
                                     "size": "small" if rt * h < 0.0024 else "large"}, [body, rim], mass=0.08,
                       region=CUP_REGION, clearance=CUP_CLEARANCE,
                       frames_O={"rim_center": transform(None, (0, 0, h))}, task_poses=task_poses,
                       dims={"radius": rt, "bottom_radius": rb, "height": h, "wall": t, "bottom": bottom,
                             "grasp_height": z_grasp, "grasp_offset": CUP_GRASP_OFFSET})


def make_rack(rng: np.random.Generator, demo: int | None = None, min_peg_height: float = 0.1) -> SceneObject:
    """A drying rack (welded): a base and 2-3 cylindrical or square pegs, each peg its own part."""
    if demo is not None:
        shape, n, height, size, color, material = "cylindrical", 3, 0.12, 0.008, "brown", "wood"
    else:
        shape = choice(rng, ("cylindrical", "square"))
        n = int(rng.integers(2, 4))
        height = float(rng.uniform(max(min_peg_height, 0.1), 0.14))
        size = float(rng.uniform(0.006, 0.009))
        color, material = choice(rng, (("brown", "wood"), ("beige", "wood"), ("white", "plastic"),
                                       ("black", "metal"), ("grey", "plastic")))
    spacing, base = 0.1, (0.1 * n + 0.04, 0.1, RACK_BASE_HEIGHT)
    desc = f"a {color} {material} drying rack with {shape} pegs"
    style = look(color, material)
    base_prim = box(base, (0, 0, 0.5 * base[2]))
    parts = [Part("base", desc, "drying rack", base_prim.mesh(), **style, collision=[base_prim])]
    frames_O = {}
    for i in range(n):
        x = (i - 0.5 * (n - 1)) * spacing
        z_mid = base[2] + 0.5 * height
        if shape == "cylindrical":
            prim = cylinder(size, height + 0.002, (x, 0, z_mid - 0.001))
            mesh = trimesh.creation.cylinder(radius=size, height=height, sections=32,
                                             transform=transform(None, (x, 0, z_mid)))
        else:
            prim = box((2 * size, 2 * size, height + 0.002), (x, 0, z_mid - 0.001))
            mesh = trimesh.creation.box(extents=(2 * size, 2 * size, height), transform=transform(None, (x, 0, z_mid)))
        parts.append(Part(f"peg_{i}", f"a {shape} peg of {desc}", "rack peg", mesh, **style, collision=[prim]))
        frames_O[f"peg_{i}_tip"] = transform(None, (x, 0, base[2] + height))
    return SceneObject("drying rack", desc, {"color": color, "material": material,
                                             "size": "large" if n == 3 else "small", "pegs": shape},
                       parts, mass=1.0, frames_O=frames_O, welded=True, rest=[rot_z(0.5 * np.pi)],
                       region=RACK_REGION, yaw_range=np.deg2rad(25),
                       dims={"peg_height": height, "peg_half_width": size, "pegs": n, "base": list(base)})


def place_on_peg_poses(X_WTip: np.ndarray, X_WCup: np.ndarray, X_WG_grasp: np.ndarray,
                       cup_bottom: float) -> list[np.ndarray]:
    """X_WG that hangs a cup held by ``X_WG_grasp`` upside down on a peg tip (several yaws)."""
    X_CG = np.linalg.inv(X_WCup) @ X_WG_grasp
    poses = []
    for yaw in np.deg2rad([0, 90, 180, 270]):
        X_TipC = transform(rot_z(yaw) @ rot_x(np.pi), (0, 0, cup_bottom + PEG_CLEARANCE))
        poses.append(X_WTip @ X_TipC @ X_CG)
    return poses
