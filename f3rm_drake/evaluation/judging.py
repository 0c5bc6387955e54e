"""When a trial succeeds (paper Sec. 4, App. E; no Drake import): the rules applied to what the
simulation reports after a grasp, a place or a drop in the bin (contact sets, touched parts, rises
and positions as numpy), and the task a text query is judged as.

A grasp succeeds when the target rose and is still between the fingers, and for part tasks the
fingers touch the intended part (``TASK_PARTS``) and none of the excluded ones
(``TASK_EXCLUDED_PARTS``). A place (cup on rack) succeeds when the released cup rests on the
rack alone with a peg tip inside it. In the language protocol the held object must then lie in
the bin (``object_in_bin``).
"""

from __future__ import annotations

import re
from typing import Iterable, Mapping, Sequence

import numpy as np

#: Part tasks: the part of the target the fingers must touch.
TASK_PARTS = {"mug_lip": "lip", "mug_handle": "handle", "caterpillar_ear": "ear",
              "screwdriver_handle": "handle"}
#: Parts that must not be touched: a lip grasp that holds the handle is the wrong part.
TASK_EXCLUDED_PARTS = {"mug_lip": ("handle",)}
#: Tasks whose poses are place poses for a held object, not grasps.
PLACE_TASKS = ("cup_on_rack",)
#: Judging task of a language query that names no part: the named object held, any part (paper Sec. 4.3).
LANGUAGE_JUDGE = "language"
#: Words of a query that name the part of a grasp task.
TASK_PART_WORDS = {"mug_lip": ("lip", "rim"), "mug_handle": ("handle",), "caterpillar_ear": ("ear", "ears"),
                   "screwdriver_handle": ("handle",)}
#: How high (m) above the bin's floor an object's origin may rest and still count as in the bin:
#: objects dropped later land on those already in it (a mug on a cup: 10 cm).
BIN_PILE_HEIGHT = 0.2
#: Cup size assumed when its ground truth gives none (m).
CUP_RADIUS, CUP_HEIGHT = 0.03, 0.1


def judged_task(query: str, retrieved_task: str | None) -> str:
    """The task a text-query grasp is judged by: ``"language"`` (the named object
    lifted and held, by any part) unless the query names a part ("the mug's
    handle"), then the grasp task of that part, on the object it names when it
    names one (the retrieved task when several fit)."""
    words = set(re.findall(r"[a-z]+", query.lower()))
    named = [t for t, part_words in TASK_PART_WORDS.items() if words & set(part_words)]
    if not named:
        return LANGUAGE_JUDGE
    candidates = [t for t in named if t.split("_")[0] in words] or named  # the object named too
    return retrieved_task if retrieved_task in candidates else candidates[0]


def held_objects(touching: Iterable[str], rise: Mapping[str, float], min_rise: float) -> list[str]:
    """The objects the fingers touch that rose at least ``min_rise`` (m), sorted: what the hand holds."""
    return sorted(n for n in touching if rise[n] >= min_rise)


def grasp_reason(task: str, target: str | None, held: Sequence[str], parts: set[str],
                 rise_lifted: Mapping[str, float], min_rise: float) -> str:
    """"success" or why a grasp for ``task`` on ``target`` failed, from the objects ``held`` at the end,
    the ``parts`` of the target the fingers touch and the rises right after the lift: "wrong part" when
    the target is held without the task's part (or with an excluded one), "wrong object" when only
    others are held, "slipped" when the target rose ``min_rise`` and fell out, else "missed"."""
    if target is None:
        return "wrong object" if held else "missed"
    if target in held:
        part = TASK_PARTS.get(task)
        excluded = set(TASK_EXCLUDED_PARTS.get(task, ())) & parts
        return "success" if (part is None or part in parts) and not excluded else "wrong part"
    if held:
        return "wrong object"
    if rise_lifted.get(target, 0.0) >= min_rise:
        return "slipped"
    return "missed"


def peg_inside(tips_C: Mapping[str, np.ndarray], dimensions: Mapping[str, float]) -> str | None:
    """The first (by name) of the peg tips ``tips_C`` (positions in the cup's frame: origin at the
    bottom centre, z up its axis) inside the cup of ``dimensions`` (radius, height): within its radius
    of the axis, between its bottom and rim; the cup hangs on that peg. None when none is."""
    radius, height = dimensions.get("radius", CUP_RADIUS), dimensions.get("height", CUP_HEIGHT)
    for frame in sorted(tips_C):
        p = tips_C[frame]
        if np.hypot(p[0], p[1]) < radius and 0.0 < p[2] < height:
            return frame
    return None


def place_reason(touching: set[str], rack: str | None, on_peg: bool) -> str:
    """"success" when the released cup, touching ``touching``, rests on the ``rack`` (not on the table)
    hanging ``on_peg``; "slipped" while the hand still touches it (held or dragged), else "missed"."""
    if "robot" in touching:
        return "slipped"
    if rack in touching and "table" not in touching and on_peg:
        return "success"
    return "missed"


def object_in_bin(p_W) -> bool:
    """Whether an object origin at ``p_W`` (at rest) lies in the bin: within its walls, at most
    ``BIN_PILE_HEIGHT`` above its floor."""
    from f3rm_drake.systems.config import BIN_CENTER, BIN_SIZE  # imported on use: f3rm_drake.systems loads torch

    d = np.asarray(p_W) - BIN_CENTER
    return bool(np.all(np.abs(d[:2]) < 0.5 * BIN_SIZE[:2]) and d[2] < BIN_PILE_HEIGHT)
