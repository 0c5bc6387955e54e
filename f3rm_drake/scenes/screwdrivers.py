"""Screwdrivers (the screwdriver_handle task), lying or standing in a welded holder."""

from __future__ import annotations

import numpy as np
import trimesh

from f3rm_drake.scenes.looks import choice, look
from f3rm_drake.scenes.objects import DOWN, LYING, UP, SceneObject
from f3rm_drake.scenes.shapes import Part, box, cylinder, gripper_pose, hex_prism, rot_x, transform


DEMO_SCREWDRIVERS = (dict(color="red", material="plastic", radius=0.015, handle=0.095, shaft=0.11),
                     dict(color="yellow", material="plastic", radius=0.016, handle=0.1, shaft=0.12))


#: A lying handle is pinched this many handle radii above its axis (the finger pads reach
#: 12 mm below the gripper frame).
LYING_GRASP_LIFT = 0.6


def make_screwdriver(rng: np.random.Generator, demo: int | None = None, standing: bool = False) -> SceneObject:
    """A screwdriver: hexagonal handle and metal shaft parts; lying, or standing (shaft down)."""
    if demo is not None:
        p = DEMO_SCREWDRIVERS[demo % len(DEMO_SCREWDRIVERS)]
    else:
        p = dict(color=choice(rng, ("red", "yellow", "blue", "black", "green", "orange")),
                 material=choice(rng, ("plastic", "rubber", "wood")), radius=float(rng.uniform(0.012, 0.018)),
                 handle=float(rng.uniform(0.08, 0.11)), shaft=float(rng.uniform(0.07, 0.14)))
    color = "brown" if p["material"] == "wood" else p["color"]
    R_h, Lh, Ls, rs = p["radius"], p["handle"], p["shaft"], 0.0035
    desc = f"a {color} screwdriver"
    handle_mesh, handle_prims = hex_prism(R_h, 0.0, Lh)
    shaft_prim = cylinder(rs, Ls, (0, 0, Lh + 0.5 * Ls))
    tip = box((0.0015, 2 * rs, 0.008), (0, 0, Lh + Ls - 0.004))
    shaft_mesh = trimesh.util.concatenate([trimesh.creation.cylinder(radius=rs, height=Ls - 0.008, sections=20,
                                                                     transform=transform(None, (0, 0, Lh + 0.5 * (Ls - 0.008)))),
                                           tip.mesh()])
    parts = [Part("handle", f"the handle of {desc}", "screwdriver handle", handle_mesh, **look(color, p["material"]),
                  collision=handle_prims),
             Part("shaft", f"the shaft of {desc}", "screwdriver shaft", shaft_mesh, **look("silver", "metal"),
                  collision=[shaft_prim])]

    def task_poses(X_WO):
        R, o = X_WO[:3, :3], X_WO[:3, 3]
        axis = R @ np.array([0, 0, 1.0])
        if standing:
            p_W = o + R @ np.array([0, 0, 0.025])
            return {"screwdriver_handle": [gripper_pose(DOWN, R @ np.array([1.0, 0, 0]), p_W),
                                           gripper_pose(DOWN, R @ np.array([0, 1.0, 0]), p_W)]}
        side = np.cross(UP, axis)
        lift = LYING_GRASP_LIFT * R_h * UP  # above the axis: fingertips stay off the table
        return {"screwdriver_handle": [gripper_pose(DOWN, side, o + R @ np.array([0, 0, f * Lh]) + lift)
                                       for f in (0.5, 0.35, 0.65)]}

    return SceneObject("screwdriver", desc, {"color": color, "material": p["material"],
                                             "size": "small" if Lh + Ls < 0.19 else "large",
                                             "pose": "standing" if standing else "lying"},
                       parts, mass=0.1, rest=[rot_x(np.pi) if standing else LYING],
                       frames_O={"handle_center": transform(None, (0, 0, 0.5 * Lh))}, task_poses=task_poses,
                       dims={"handle_radius": R_h, "handle_length": Lh, "shaft_length": Ls})


def make_holder(rng: np.random.Generator, shaft_length: float) -> SceneObject:
    """A welded screwdriver stand: a plate with a hole, on two legs, taller than the shaft."""
    color, material = choice(rng, (("brown", "wood"), ("black", "plastic"), ("grey", "metal")))
    height, side, hole, plate = shaft_length + 0.015, 0.07, 0.010, 0.012
    desc = f"a {color} {material} screwdriver holder"
    z = height - 0.5 * plate
    w = 0.5 * (side - hole)
    prims = [box((w, side, plate), (s * (0.5 * hole + 0.5 * w), 0, z)) for s in (1, -1)]
    prims += [box((hole, w, plate), (0, s * (0.5 * hole + 0.5 * w), z)) for s in (1, -1)]
    prims += [box((side, 0.01, height - plate), (0, s * (0.5 * side - 0.005), 0.5 * (height - plate))) for s in (1, -1)]
    part = Part("stand", desc, "screwdriver holder", trimesh.util.concatenate([q.mesh() for q in prims]),
                **look(color, material), collision=prims)
    obj = SceneObject("screwdriver holder", desc, {"color": color, "material": material, "size": "small"},
                      [part], mass=0.5, welded=True, dims={"height": height})
    return obj


def stand_in(holder: SceneObject, screwdriver: SceneObject) -> None:
    """Mounts a standing screwdriver in a holder: shaft down the hole, handle on the plate."""
    screwdriver.mount = (holder, transform(rot_x(np.pi), (0, 0, holder.dims["height"]
                                                          + screwdriver.dims["handle_length"])))
