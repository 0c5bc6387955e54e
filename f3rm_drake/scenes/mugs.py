"""Mugs (the mug_lip and mug_handle tasks): body, lip and handle parts."""

from __future__ import annotations

import numpy as np

from f3rm_drake.scenes.looks import choice, look
from f3rm_drake.scenes.objects import DOWN, RIM_GRASP_DEPTH, SceneObject, size_word
from f3rm_drake.scenes.shapes import Part, cylinder, gripper_pose, revolve, ring_of_boxes, transform, tube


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
        tilted = -np.cos(0.5) * outward + np.sin(0.5) * DOWN
        handle_poses = [gripper_pose(DOWN, side, p_W), gripper_pose(-outward, side, p_W),
                        gripper_pose(tilted, side, p_W)]
        return {"mug_lip": lip_poses, "mug_handle": handle_poses}

    volume = np.pi * r * r * h * 1000.0
    return SceneObject("mug", desc, {"color": p["color"], "material": p["material"],
                                     "size": size_word(volume, 0.32, 0.6), "handle": p["handle"]},
                       [body, lip, handle], mass=0.3, frames_O=frames_O, task_poses=task_poses,
                       dims={"radius": r, "height": h, "wall": t, "handle_reach": p["reach"],
                             "handle_center_z": zc})
