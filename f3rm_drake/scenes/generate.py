"""Scene generation: a scene directory fully determined by (family, seed, distractors, role).

``generate_scene`` samples the task objects and distractors, lays them out
without overlap in random stable poses inside the reachable workspace, lets
the ``settle`` step it is given bring them to rest, and writes the scene
directory (see ``docs/scenes.md``). The Drake settling step and the entry
point that uses it are ``f3rm_drake.systems.scene_settle.settle_scene`` and
``generate_settled_scene``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import ConvexHull

from f3rm_drake import frames
from f3rm_drake.io import atomic_directory, atomic_write_bytes, atomic_write_json
from f3rm_drake.scenes.caterpillars import make_caterpillar
from f3rm_drake.scenes.cups_and_racks import make_cup, make_rack, place_on_peg_poses
from f3rm_drake.scenes.distractors import (DRAKE_ITEMS, drake_item, make_ball, make_bowl, make_box, make_can,
                                           make_marker, make_spoon, make_tape)
from f3rm_drake.scenes.labels import FIRST_OBJECT_LABEL, FIXED_LABELS
from f3rm_drake.scenes.mugs import make_mug
from f3rm_drake.scenes.objects import SceneObject
from f3rm_drake.scenes.screwdrivers import make_holder, make_screwdriver, stand_in
from f3rm_drake.scenes.sdf import BODY_LINK, directives_yaml, rounded_pose, write_object
from f3rm_drake.scenes.shapes import rot_z, transform

TASK_FAMILIES = ("mug_lip", "mug_handle", "caterpillar_ear", "screwdriver_handle", "cup_on_rack")
SCENE_FAMILIES = TASK_FAMILIES + ("language",)
ROLES = ("test", "demo")
SCENE_FORMAT, SCENE_VERSION = "f3rm-drake-scene", 1
DIRECTIVES_FILE, SCENE_FILE = "scene.dmd.yaml", "scene.json"
#: Where object origins are placed (reachable by the Panda from above).
PLACEMENT_MIN = np.array([0.35, -0.30])
PLACEMENT_MAX = np.array([0.70, 0.30])
#: Free gap between object footprints, and the drop height before settling.
CLEARANCE = 0.015
TARGET_CLEARANCE = 0.05
DROP = 0.001
DEFAULT_OUT = Path(__file__).resolve().parents[2] / "models" / "generated"

#: Distractor makers (every family draws from these).
DISTRACTORS: dict[str, Callable[[np.random.Generator], SceneObject]] = {
    "box": make_box,
    "can": make_can,
    "ball": make_ball,
    "bowl": make_bowl,
    **{key: drake_item(key) for key in DRAKE_ITEMS},
}
#: Out-of-distribution objects of the language protocol (paper Sec. 4.3).
OOD_OBJECTS: dict[str, Callable[[np.random.Generator], SceneObject]] = {
    "bowl": make_bowl,
    "tape": make_tape,
    "marker": make_marker,
    "spoon": make_spoon,
}


def _pick(rng: np.random.Generator, makers: dict) -> Callable:
    keys = sorted(makers)
    return makers[keys[int(rng.integers(len(keys)))]]


def _screwdriver_objects(rng: np.random.Generator, demo: int | None) -> list[SceneObject]:
    """A screwdriver lying down, or standing in a welded holder (demo 0 stands, demo 1 lies)."""
    standing = demo % 2 == 0 if demo is not None else bool(rng.random() < 0.5)
    screwdriver = make_screwdriver(rng, demo, standing=standing)
    if not standing:
        return [screwdriver]
    holder = make_holder(rng, screwdriver.dims["shaft_length"])
    stand_in(holder, screwdriver)
    return [holder, screwdriver]


def _task_objects(family: str, rng: np.random.Generator, demo: int | None) -> list[SceneObject]:
    """The objects a family's task is about (role 'target'); welded ones first."""
    if family in ("mug_lip", "mug_handle"):
        return [make_mug(rng, demo)]
    if family == "caterpillar_ear":
        return [make_caterpillar(rng, demo)]
    if family == "screwdriver_handle":
        return _screwdriver_objects(rng, demo)
    if family == "cup_on_rack":
        cup = make_cup(rng, demo)
        rack = make_rack(rng, demo, min_peg_height=cup.dims["height"] + 0.01)
        return [rack, cup]
    # language: mugs of different colours / materials, one other task object, OOD objects.
    mugs: list[SceneObject] = []
    while len(mugs) < 2:
        mug = make_mug(rng)
        if all(m.description != mug.description for m in mugs):
            mugs.append(mug)
    other = [make_caterpillar, make_cup,
             lambda r: make_screwdriver(r)][int(rng.integers(3))](rng)
    return mugs + [other] + [_pick(rng, OOD_OBJECTS)(rng) for _ in range(2)]


def _footprint(obj: SceneObject, R: np.ndarray) -> tuple[np.ndarray, float]:
    """(xy hull polygon of the object rotated by R, the height that puts its lowest point on z=0)."""
    verts = obj.hull().vertices @ R.T
    xy = verts[:, :2]
    return xy[ConvexHull(xy).vertices], float(-verts[:, 2].min())


def _separated(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """True when convex polygons a and b are at least ``gap`` apart along some edge normal."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], 1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.min(0) - pb.max(0) >= gap) | (pb.min(0) - pa.max(0) >= gap)):
            return True
    return False


def layout(objs: list[SceneObject], rng: np.random.Generator, roles: list[str] | None = None,
           tries: int = 400) -> list[np.ndarray | None]:
    """Random non-overlapping resting poses X_WO inside the workspace, in order.

    Footprints keep ``CLEARANCE`` apart, ``TARGET_CLEARANCE`` around targets
    (room for the hand), or an object's own ``clearance``. A distractor that
    finds no free spot in ``tries`` gets None (the caller leaves it out); a
    target that finds none is an error."""
    roles = roles or ["distractor"] * len(objs)
    placed: list[tuple[np.ndarray, float]] = []
    poses: list[np.ndarray] = []
    ws_min, ws_max = frames.WORKSPACE_MIN[:2] + 0.01, frames.WORKSPACE_MAX[:2] - 0.01
    for obj, role in zip(objs, roles):
        margin = obj.clearance if obj.clearance is not None else TARGET_CLEARANCE if role == "target" else CLEARANCE
        if obj.mount is not None:
            parent, X_PO = obj.mount
            poses.append(poses[objs.index(parent)] @ X_PO @ transform(None, (0, 0, -DROP)))
            continue
        for _ in range(tries):
            R_rest = obj.rest[int(rng.integers(len(obj.rest)))]
            R = rot_z(float(rng.uniform(-obj.yaw_range, obj.yaw_range))) @ R_rest
            poly, z = _footprint(obj, R)
            centre = 0.5 * (poly.min(0) + poly.max(0))
            lo, hi = obj.region if obj.region is not None else (PLACEMENT_MIN, PLACEMENT_MAX)
            xy = rng.uniform(lo, hi) - centre
            poly = poly + xy
            if np.any(poly.min(0) < ws_min) or np.any(poly.max(0) > ws_max):
                continue
            if all(_separated(poly, other, max(margin, other_margin)) for other, other_margin in placed):
                placed.append((poly, margin))
                poses.append(transform(R, (xy[0], xy[1], z + (0.0 if obj.welded else DROP))))
                break
        else:
            if role == "target":
                raise RuntimeError(f"could not place {obj.name} ({obj.description}) without overlap in "
                                   f"{tries} tries; use fewer distractors")
            poses.append(None)
    return poses


def build_objects(family: str, seed: int, num_distractors: int, role: str) -> tuple[list[SceneObject], list[str]]:
    """The scene's objects (named, in order) and their roles; deterministic in the arguments."""
    check_arguments(family, seed, num_distractors, role)
    rng = np.random.default_rng([SCENE_FAMILIES.index(family), seed, num_distractors, ROLES.index(role)])
    demo = seed if role == "demo" else None
    objs = _task_objects(family, rng, demo)
    roles = ["target"] * len(objs)
    pool = {**DISTRACTORS, **OOD_OBJECTS} if family == "language" else DISTRACTORS
    for _ in range(num_distractors):
        objs.append(_pick(rng, pool)(rng))
        roles.append("distractor")
    counts: dict[str, int] = {}
    for obj in objs:
        obj.name = f"{obj.category.replace(' ', '_')}_{counts.get(obj.category, 0)}"
        counts[obj.category] = counts.get(obj.category, 0) + 1
    return objs, roles


def check_arguments(family: str, seed: int, num_distractors: int, role: str) -> None:
    """ValueError naming the valid values when an argument is wrong."""
    if family not in SCENE_FAMILIES:
        raise ValueError(f"unknown task family {family!r}; valid families: {', '.join(SCENE_FAMILIES)}")
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; valid roles: {', '.join(ROLES)}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(num_distractors, (int, np.integer)) or isinstance(num_distractors, bool) \
            or num_distractors < 0:
        raise ValueError(f"num_distractors must be a non-negative integer (0, 1, 2, ...), got {num_distractors!r}")


def scene_name(family: str, seed: int, num_distractors: int, role: str) -> str:
    return f"{family}_{role}_s{seed}_d{num_distractors}"


def _ground_truth(family, seed, num_distractors, role, objs, roles, poses) -> dict:
    labels = {str(k): dict(v) for k, v in FIXED_LABELS.items()}
    label = FIRST_OBJECT_LABEL
    entries = []
    for obj, obj_role, X_WO in zip(objs, roles, poses):
        parts = []
        for part in obj.parts:
            parts.append({"name": part.name, "label": label, "description": part.description,
                          "category": part.category})
            labels[str(label)] = {"object": obj.name, "part": part.name, "description": part.description,
                                  "category": part.category}
            label += 1
        entries.append({
            "name": obj.name, "category": obj.category, "description": obj.description, "role": obj_role,
            "attributes": obj.attributes, "X_WO": X_WO, "body": f"{obj.name}::{BODY_LINK}",
            "welded": obj.welded, "parts": parts, "dimensions": obj.dims,
            "frames": {k: X_WO @ X_OF for k, X_OF in obj.frames_O.items()},
            "task_poses": obj.task_poses(X_WO)})
    _add_place_poses(objs, entries)
    return {"format": SCENE_FORMAT, "version": SCENE_VERSION,
            "scene": {"task_family": family, "seed": int(seed), "num_distractors": int(num_distractors),
                      "role": role, "directory": "."},
            "world_frame": "panda_link0", "directives": DIRECTIVES_FILE,
            "workspace": {"min": frames.WORKSPACE_MIN, "max": frames.WORKSPACE_MAX},
            "labels": labels, "objects": entries}


def _add_place_poses(objs: list[SceneObject], entries: list[dict]) -> None:
    """Racks get ``task_poses["cup_on_rack"]``: hang the scene's first cup (held by its
    canonical ``cup_grasp``) upside down on each peg, pegs in order."""
    cups = [(o, e) for o, e in zip(objs, entries) if "cup_grasp" in e["task_poses"]]
    if not cups:
        return
    cup, cup_entry = cups[0]
    X_WG_grasp = np.asarray(cup_entry["task_poses"]["cup_grasp"][0])
    for obj, entry in zip(objs, entries):
        tips = sorted(k for k in entry["frames"] if k.startswith("peg_") and k.endswith("_tip"))
        if tips:
            entry["task_poses"]["cup_on_rack"] = [
                X for k in tips for X in place_on_peg_poses(
                    np.asarray(entry["frames"][k]), np.asarray(cup_entry["X_WO"]), X_WG_grasp, cup.dims["bottom"])]
            entry["holds"] = cup.name


def _round_floats(obj):
    """Rounds every float in a JSON-able tree to 1e-9 (stable, readable files)."""
    if isinstance(obj, dict):
        return {k: _round_floats(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_round_floats(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _round_floats(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        v = round(float(obj), 9)
        return 0.0 if v == 0 else v
    return obj


def generate_scene(task_family: str, seed: int, num_distractors: int = 3, out_dir=None,
                   role: str = "test", overwrite: bool = True, *,
                   settle: Callable[[Path], dict[str, np.ndarray]]) -> Path:
    """Writes the scene directory of (family, seed, distractors, role) and returns its path.

    ``out_dir`` is the scene directory itself (default
    ``models/generated/<family>_<role>_s<seed>_d<n>``). ``settle(scene_dir)``
    gets the directory written with the objects at their drop poses and returns
    X_WO of every object at rest; the free objects are written at those poses.
    The directory appears only when complete; on any error nothing is left behind.
    """
    check_arguments(task_family, seed, num_distractors, role)
    name = scene_name(task_family, seed, num_distractors, role)
    out = Path(out_dir) if out_dir is not None else DEFAULT_OUT / name
    objs, roles = build_objects(task_family, seed, num_distractors, role)
    rng = np.random.default_rng([SCENE_FAMILIES.index(task_family), seed, num_distractors,
                                 ROLES.index(role), 1])
    poses = layout(objs, rng, roles)
    keep = [i for i, X in enumerate(poses) if X is not None]  # distractors that did not fit are left out
    objs, roles, poses = [objs[i] for i in keep], [roles[i] for i in keep], [rounded_pose(poses[i]) for i in keep]
    header = (f"f3rm-drake scene {name}: task family {task_family}, seed {seed}, "
              f"{num_distractors} distractors, role {role}.\n"
              f"Objects at their settled rest poses; load with f3rm_drake.systems.world.add_scene,\n"
              f"which maps package://f3rm_scene to this directory.")
    with atomic_directory(out, overwrite=overwrite) as tmp:
        urls = [write_object(obj, tmp) for obj in objs]

        def write(poses):
            atomic_write_bytes(tmp / DIRECTIVES_FILE, directives_yaml(objs, urls, poses, header).encode())
            truth = _ground_truth(task_family, seed, num_distractors, role, objs, roles, poses)
            atomic_write_json(tmp / SCENE_FILE, _round_floats(truth))

        write(poses)  # the drop poses, then the settled ones
        settled = settle(tmp)
        write([X if obj.welded else rounded_pose(settled[obj.name]) for obj, X in zip(objs, poses)])
    return out


def scene_digest(scene_dir) -> str:
    """SHA-256 over every file of a scene directory (names and bytes), for determinism checks."""
    h = hashlib.sha256()
    root = Path(scene_dir)
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()
