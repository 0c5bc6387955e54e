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
    rot_z,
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
    collision geometry is a mesh (drake_models items); ``mount`` = (parent,
    X_PO) places the object on a welded parent instead of on the table;
    ``region`` ((x_min, y_min), (x_max, y_max)) overrides where its centre goes
    and ``yaw_range`` bounds its random yaw (+-, radians) about the rest pose;
    ``clearance`` (m), when set, is the free room ``layout`` keeps around it
    instead of its role's default.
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
    mount: tuple["SceneObject", np.ndarray] | None = None
    region: tuple[tuple[float, float], tuple[float, float]] | None = None
    yaw_range: float = np.pi
    clearance: float | None = None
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


def make_bowl(rng: np.random.Generator) -> SceneObject:
    """A ceramic / plastic / metal bowl (a tapered wall of boxes on a foot)."""
    material = choice(rng, ("ceramic", "plastic", "metal"))
    color = "silver" if material == "metal" else choice(rng, DISTRACTOR_COLORS)
    r_top, h = float(rng.uniform(0.055, 0.075)), float(rng.uniform(0.04, 0.06))
    r_bot, t = 0.55 * r_top, 0.005
    desc = f"a {color} {material} bowl"
    mesh = revolve([[0, 0], [r_bot, 0], [r_top, h], [r_top - t, h], [r_bot - t, t], [0, t], [0, 0]])
    prims = [cylinder(r_bot, t, (0, 0, 0.5 * t))] + ring_of_boxes(r_bot - t, r_bot, t, h, n=20,
                                                                   r_in_top=r_top - t, r_out_top=r_top)
    part = Part("body", desc, "bowl", mesh, **look(color, material), collision=prims)
    frames_O = {"rim_center": transform(None, (0, 0, h))}

    def task_poses(X_WO):  # the bowl is grasped like a mug by its lip (paper Sec. 4.3)
        R, o = X_WO[:3, :3], X_WO[:3, 3]
        radial = R @ np.array([-1.0, 0, 0])
        p_W = o + R @ np.array([-(r_top - 0.5 * t), 0, h - RIM_GRASP_DEPTH])
        return {"mug_lip": [gripper_pose(DOWN, radial, p_W)]}

    return SceneObject("bowl", desc, {"color": color, "material": material,
                                      "size": "small" if r_top < 0.065 else "large"}, [part], mass=0.25,
                       frames_O=frames_O, task_poses=task_poses, dims={"radius": r_top, "height": h, "wall": t})


#: drake_models items (visual, convex / soft collision mesh, category, description, attributes,
#: mass, layout cylinder (radius, length, centre z) standing in for the mesh when laying out).
DRAKE_ITEMS = {
    "drake_bowl": ("dishes/assets/evo_bowl.gltf", "dishes/assets/evo_bowl_col.obj", "bowl", "a white plastic bowl",
                   {"color": "white", "material": "plastic", "size": "large"}, 0.2, (0.0734, 0.0613, 0.0)),
    "plate": ("dishes/assets/plate_8in.gltf", "dishes/assets/plate_8in_col.obj", "plate", "a white ceramic plate",
              {"color": "white", "material": "ceramic", "size": "large"}, 0.375, (0.0981, 0.0178, 0.0091)),
    "pepper": ("veggies/assets/yellow_bell_pepper_no_stem_low.gltf", "veggies/assets/yellow_bell_pepper_no_stem_low.vtk",
               "pepper", "a yellow bell pepper", {"color": "yellow", "material": "vegetable", "size": "small"},
               0.159, (0.0403, 0.0806, 0.0403)),
}


def drake_item(key: str) -> Callable[[np.random.Generator], SceneObject]:
    """Maker of a drake_models item (bowl, plate, pepper) under our own label and description."""
    visual, collision, category, desc, attributes, mass, (r, length, z) = DRAKE_ITEMS[key]

    def make(rng: np.random.Generator) -> SceneObject:
        part = Part("body", desc, category, None, mesh_url=f"package://drake_models/{visual}",
                    collision_urls=[f"package://drake_models/{collision}"])
        return SceneObject(category, desc, dict(attributes), [part], mass=mass, layout=[cylinder(r, length, (0, 0, z))])
    make.__doc__ = f"The drake_models {key.replace('_', ' ')}."
    return make


def make_tape(rng: np.random.Generator) -> SceneObject:
    """A roll of tape lying flat (out-of-distribution for the mug tasks)."""
    kind, color = choice(rng, (("masking", "beige"), ("duct", "silver"), ("electrical", "black"),
                               ("packing", "brown"), ("electrical", "blue")))
    r_in, r_out = float(rng.uniform(0.022, 0.03)), float(rng.uniform(0.042, 0.055))
    h = float(rng.uniform(0.02, 0.05))
    desc = f"a roll of {color} {kind} tape"
    mesh = revolve([[r_in, 0], [r_out, 0], [r_out, h], [r_in, h], [r_in, 0]])
    part = Part("body", desc, "tape", mesh, **look(color, "paper" if kind == "masking" else "plastic"),
                collision=ring_of_boxes(r_in, r_out, 0.0, h, n=16))
    return SceneObject("tape", desc, {"color": color, "material": "tape",
                                      "size": "small" if r_out < 0.048 else "large"}, [part], mass=0.12,
                       dims={"inner_radius": r_in, "outer_radius": r_out, "height": h})


def _hex_prism(circumradius: float, z0: float, z1: float) -> tuple[trimesh.Trimesh, list[Primitive]]:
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


#: Rest rotation of a z-axis object lying on its +x flat (object z -> world x, +x -> down).
LYING = rot_y(0.5 * np.pi)


def make_marker(rng: np.random.Generator) -> SceneObject:
    """A whiteboard marker lying down: barrel and cap parts."""
    color = choice(rng, ("black", "blue", "red", "green"))
    r, length, cap = float(rng.uniform(0.008, 0.011)), float(rng.uniform(0.11, 0.14)), 0.045
    desc = f"a {color} whiteboard marker"
    barrel_mesh, barrel_prims = _hex_prism(r, 0.0, length - cap)
    cap_mesh, cap_prims = _hex_prism(r * 1.08, length - cap, length)
    barrel = Part("barrel", f"the barrel of {desc}", "marker", barrel_mesh, **look("white", "plastic"),
                  collision=barrel_prims)
    cap_part = Part("cap", f"the cap of {desc}", "marker cap", cap_mesh, **look(color, "plastic"),
                    collision=cap_prims)
    return SceneObject("marker", desc, {"color": color, "material": "plastic", "size": "small"},
                       [barrel, cap_part], mass=0.02, rest=[LYING],
                       dims={"radius": r, "length": length})


#: Spoon handle cross-section (width, thickness) and the height of its arch's crest above the table (m).
SPOON_HANDLE = (0.012, 0.004)
SPOON_CREST = 0.018


def _bar(a: np.ndarray, b: np.ndarray, width: float, thickness: float) -> Primitive:
    """A box from point ``a`` to point ``b`` (in the object's xz plane), ``width`` across in y."""
    d = b - a
    pitch = float(np.arctan2(-d[2], d[0]))  # about y: +x tilted toward +z for a rising bar
    return box((float(np.hypot(d[0], d[2])), width, thickness), 0.5 * (a + b), rot_y(pitch))


def make_spoon(rng: np.random.Generator) -> SceneObject:
    """A metal / wooden / plastic spoon lying on its back (a utensil, out of distribution).

    Like a real spoon on a table, the handle arches: it rises from the bowl's rim to a crest
    ``SPOON_CREST`` high a third of the way along (frame ``handle_crest``, at the handle's centre
    line, axes as the object's), then runs down to its end on the table; a top-down grasp closes on
    the crest with the fingertips off the table.
    """
    material = choice(rng, ("metal", "wood", "plastic"))
    color = {"metal": "silver", "wood": "brown"}.get(material, choice(rng, ("white", "red", "black")))
    length = float(rng.uniform(0.13, 0.17))
    bowl_r = (0.028, 0.018, 0.006)
    handle_len = length - 2 * bowl_r[0]
    desc = f"a {color} {material} spoon"
    head = ellipsoid(bowl_r, (0.5 * handle_len + bowl_r[0] * 0.85, 0, bowl_r[2]))
    width, thickness = SPOON_HANDLE
    rim = np.array([0.5 * handle_len + 0.004, 0.0, bowl_r[2] + 0.5 * thickness])
    crest = np.array([0.5 * handle_len - handle_len / 3, 0.0, SPOON_CREST - 0.5 * thickness])
    end = np.array([-0.5 * handle_len, 0.0, 0.5 * thickness])
    neck, grip = _bar(rim, crest, 0.75 * width, thickness), _bar(crest, end, width, thickness)
    parts = [Part("handle", f"the handle of {desc}", "spoon handle", primitives_mesh([neck, grip]),
                  **look(color, material), collision=[neck, grip]),
             Part("head", desc, "spoon", head.mesh(), **look(color, material), collision=[head])]
    return SceneObject("spoon", desc, {"color": color, "material": material, "size": "small"}, parts, mass=0.04,
                       frames_O={"handle_crest": transform(None, crest)}, dims={"length": length})


# ----------------------------------------------------------------------------- cups and racks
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
#: fingers, 20 cm wide) must pass beside it (5 cm left 3 of 10 place scenes without a pick).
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


# ----------------------------------------------------------------------------- caterpillar
DEMO_CATERPILLARS = (dict(body="green", ears="yellow", segments=5, radius=0.018, ear_w=0.012, ear_h=0.02),
                     dict(body="green", ears="yellow", segments=5, radius=0.018, ear_w=0.012, ear_h=0.02))


#: Where an ear is pinched: this fraction of its half-height above its centre; ear thickness.
EAR_GRASP = 0.45
EAR_THICKNESS = 0.012


def make_caterpillar(rng: np.random.Generator, demo: int | None = None) -> SceneObject:
    """A plush caterpillar: body segments, a head and two ears (each ear its own part)."""
    if demo is not None:
        p = DEMO_CATERPILLARS[demo % len(DEMO_CATERPILLARS)]
    else:
        body_color = choice(rng, ("green", "orange", "purple", "blue", "yellow", "pink", "teal"))
        p = dict(body=body_color, ears=choice(rng, [c for c in ("yellow", "red", "white", "orange", "blue", "pink")
                                                    if c != body_color]),
                 segments=int(rng.integers(4, 7)), radius=float(rng.uniform(0.015, 0.021)),
                 ear_w=float(rng.uniform(0.010, 0.014)), ear_h=float(rng.uniform(0.018, 0.024)))
    rs, n = p["radius"], p["segments"]
    spacing, rh = 1.45 * rs, 1.3 * rs
    desc = f"a {p['body']} plush caterpillar toy"
    xs = (np.arange(n) - n) * spacing  # body behind the head at x = 0
    seg = [sphere(rs, (x, 0, rs)) for x in xs]
    length = -xs[0]
    belly = box((length, rs, 0.006), (xs[0] + 0.5 * length, 0, 0.003))
    body_mesh = trimesh.util.concatenate([s.mesh() for s in seg] + [belly.mesh()])
    body = Part("body", desc, "caterpillar", body_mesh, **look(p["body"], "plush"), collision=seg + [belly])
    head_prim = sphere(rh, (0, 0, rh))
    head = Part("head", f"the head of {desc}", "caterpillar head", head_prim.mesh(), **look(p["body"], "plush"),
                collision=[head_prim])
    eyes = [sphere(0.22 * rh, (0.8 * rh, s * 0.4 * rh, 1.3 * rh)) for s in (1.0, -1.0)]
    eye_part = Part("eyes", f"the eyes of {desc}", "caterpillar eyes", primitives_mesh(eyes),
                    **look("black", "plastic"), collision=eyes)
    parts, frames_O = [body, head, eye_part], {}
    ear_z = 1.75 * rh + 0.6 * p["ear_h"]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        centre = (0.0, sign * (0.35 * rh + p["ear_w"]), ear_z)
        R_ear = rot_x(-sign * np.deg2rad(20))
        # A flat oval ear (thin along x, so a pinch across it pushes straight, not out);
        # the collision box is inscribed in the oval, its +-x faces on the ear's faces.
        a = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
        oval = np.stack([p["ear_w"] * np.cos(a), p["ear_h"] * np.sin(a)], 1)
        pts = np.vstack([np.c_[np.full(32, s), oval] for s in (-EAR_THICKNESS / 2, EAR_THICKNESS / 2)])
        mesh = trimesh.convex.convex_hull(pts)
        mesh.apply_transform(transform(R_ear, centre))
        prim = box((EAR_THICKNESS, np.sqrt(2) * p["ear_w"], np.sqrt(2) * p["ear_h"]), centre, R_ear)
        parts.append(Part(f"ear_{side}", f"the ear of {desc}", "caterpillar ear", mesh,
                          **look(p["ears"], "plush"), collision=[prim]))
        # Pinch the upper half of the ear, so the fingertips stay clear of the head.
        frames_O[f"ear_{side}"] = transform(R_ear, np.array(centre) + R_ear @ [0, 0, EAR_GRASP * p["ear_h"]])

    def task_poses(X_WO):
        R, o = X_WO[:3, :3], X_WO[:3, 3]
        forward = R @ np.array([1.0, 0, 0])
        return {"caterpillar_ear": [gripper_pose(DOWN, forward, X_WO[:3, :3] @ frames_O[k][:3, 3] + o)
                                    for k in ("ear_left", "ear_right")]}

    return SceneObject("caterpillar", desc, {"color": p["body"], "material": "plush",
                                             "size": "small" if n * rs < 0.09 else "large", "ears": p["ears"]},
                       parts, mass=0.08, frames_O=frames_O, task_poses=task_poses,
                       dims={"segment_radius": rs, "head_radius": rh, "ear_height": p["ear_h"]})


# ----------------------------------------------------------------------------- screwdrivers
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
    handle_mesh, handle_prims = _hex_prism(R_h, 0.0, Lh)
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
