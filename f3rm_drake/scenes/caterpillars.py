"""Plush caterpillars (the caterpillar_ear task): body, head, eyes and two ear parts."""

from __future__ import annotations

import numpy as np
import trimesh

from f3rm_drake.scenes.looks import choice, look
from f3rm_drake.scenes.objects import DOWN, SceneObject
from f3rm_drake.scenes.shapes import Part, box, gripper_pose, primitives_mesh, rot_x, sphere, transform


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
