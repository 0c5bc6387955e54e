"""Distractors (boxes, cans, balls, bowls, drake_models items) and the language
protocol's out-of-distribution objects (bowl, tape, marker, spoon)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from f3rm_drake.scenes.looks import choice, look
from f3rm_drake.scenes.objects import DOWN, LYING, RIM_GRASP_DEPTH, SceneObject, size_word
from f3rm_drake.scenes.shapes import (Part, Primitive, box, cylinder, ellipsoid, gripper_pose, hex_prism,
                                      primitives_mesh, revolve, ring_of_boxes, rot_y, sphere, transform)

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


def make_marker(rng: np.random.Generator) -> SceneObject:
    """A whiteboard marker lying down: barrel and cap parts."""
    color = choice(rng, ("black", "blue", "red", "green"))
    r, length, cap = float(rng.uniform(0.008, 0.011)), float(rng.uniform(0.11, 0.14)), 0.045
    desc = f"a {color} whiteboard marker"
    barrel_mesh, barrel_prims = hex_prism(r, 0.0, length - cap)
    cap_mesh, cap_prims = hex_prism(r * 1.08, length - cap, length)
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
