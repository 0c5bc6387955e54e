"""The paper's two experiments as lists of replayable trial specs (no Drake import).

- Few-shot (Table 1): 5 tasks; 2 demos per task, each from its own demo
  scene (role "demo", seeds 0 and 1: the two demo instances); ``scenes``
  test scenes per task (role "test", novel instances among distractors).
- Language (Table 2): ``scenes`` mixed "language" scenes; queries in the
  paper's categories (colour, material, relational, general, OOD) generated
  from each scene's ground-truth attributes; the few-shot demos serve as the
  tasks retrieved by text; queries in one scene run in a row without
  rescanning, each grasped object dropped in the bin (how each is judged:
  ``judging``).

A spec holds everything needed to replay a trial: the scene family, seed,
role and distractor count of its scene and of its demo scenes.
"""

from __future__ import annotations

import numpy as np

from f3rm_drake.evaluation.judging import PLACE_TASKS
from f3rm_drake.scenes import TASK_FAMILIES

PROTOCOLS = ("fewshot", "language")
DEMO_SEEDS = (0, 1)
#: Seeds of test scenes start here (apart from the demo seeds).
FEWSHOT_SEED0 = 100
LANGUAGE_SEED0 = 500
NUM_DISTRACTORS = 3
#: A relational query ("the mug next to the bowl") needs its target this much (m)
#: closer to the neighbour's category than any other object of its own category.
RELATION_MARGIN = 0.05
LANGUAGE_CATEGORIES = ("color", "material", "relational", "general", "ood")
#: Categories the demos cover (paper: mugs, screwdrivers, caterpillar, cups / racks).
DEMO_CATEGORIES = ("mug", "screwdriver", "caterpillar", "cup", "drying rack")
#: Grasp tasks used for language retrieval (a place task needs a held object).
LANGUAGE_TASKS = tuple(t for t in TASK_FAMILIES if t not in PLACE_TASKS)


def scene_spec(family: str, seed: int, role: str = "test", num_distractors: int = NUM_DISTRACTORS) -> dict:
    return {"family": family, "seed": int(seed), "role": role, "num_distractors": int(num_distractors)}


def scene_name(spec: dict) -> str:
    """Directory name of a scene spec (also the name of its scan)."""
    return f"{spec['family']}_{spec['role']}_s{spec['seed']}_d{spec['num_distractors']}"


def demo_scenes(task: str) -> list[dict]:
    return [scene_spec(task, s, "demo") for s in DEMO_SEEDS]


def _first_index(first_seed: int | None, seed0: int, protocol: str) -> int:
    """The index of the first test scene: ``first_seed`` less the protocol's first seed (ids and seeds
    stay one to one, so two seed sets never share a record)."""
    if first_seed is None:
        return 0
    if first_seed < seed0:
        raise ValueError(f"{protocol} test scene seeds start at {seed0} (below are demo and other scenes), "
                         f"got first seed {first_seed}")
    return int(first_seed) - seed0


def fewshot_trials(teacher: str, scenes: int = 10, tasks=TASK_FAMILIES, first_seed: int | None = None) -> list[dict]:
    """One spec per (task, test scene); the test scenes' seeds run from ``first_seed`` (default
    ``FEWSHOT_SEED0``), the spec id numbering the scene by its seed less ``FEWSHOT_SEED0``."""
    start = _first_index(first_seed, FEWSHOT_SEED0, "fewshot")
    return [{"id": f"fewshot/{teacher}/{task}/{i:03d}", "protocol": "fewshot", "teacher": teacher,
             "task": task, "scene": scene_spec(task, FEWSHOT_SEED0 + i), "demo_scenes": demo_scenes(task)}
            for task in tasks for i in range(start, start + scenes)]


def language_sessions(teacher: str, scenes: int = 10, first_seed: int | None = None) -> list[dict]:
    """One spec per language scene (seeds from ``first_seed``, default ``LANGUAGE_SEED0``); its queries are
    generated from the scene (``language_queries``) when the scene exists, so they are fixed by the seed."""
    start = _first_index(first_seed, LANGUAGE_SEED0, "language")
    return [{"id": f"language/{teacher}/{i:03d}", "protocol": "language", "teacher": teacher,
             "scene": scene_spec("language", LANGUAGE_SEED0 + i),
             "demo_scenes": {t: demo_scenes(t) for t in LANGUAGE_TASKS}} for i in range(start, start + scenes)]


def _position(obj: dict) -> np.ndarray:
    return np.asarray(obj["X_WO"])[:3, 3]


def _distance_to(obj: dict, others: list[dict]) -> float:
    return min((float(np.linalg.norm(_position(o) - _position(obj))) for o in others), default=np.inf)


def _relation(obj: dict, same: list[dict], objects: list[dict]) -> dict | None:
    """The object of another category nearest to ``obj``, when that singles ``obj`` out
    among ``same`` (its category): every other one is ``RELATION_MARGIN`` farther
    from that neighbour's category. None otherwise."""
    others = [o for o in objects if o["category"] != obj["category"]]
    if not others or len(same) < 2:
        return None
    neighbour = min(others, key=lambda o: float(np.linalg.norm(_position(o) - _position(obj))))
    near = [o for o in objects if o["category"] == neighbour["category"]]
    d = _distance_to(obj, near)
    if all(_distance_to(s, near) >= d + RELATION_MARGIN for s in same if s["name"] != obj["name"]):
        return neighbour
    return None


def language_queries(ground_truth: dict, per_scene: int = 5, seed: int = 0) -> list[dict]:
    """Queries (text, category, target object) from a scene's ground truth.

    colour / material: "the <colour|material> <category>" where that attribute
    singles the object out among its category; general: "<category>" where the
    category is unique; relational: "the <category> next to the <neighbour>" where
    the target is the one of its category nearest to the neighbour's category;
    ood: an object of a category the demos do not cover. At most one query per
    target, ``per_scene`` in all, cycling through the categories from the one
    ``seed`` picks (so a sweep's categories are balanced).
    """
    objects = [o for o in ground_truth["objects"] if not o.get("welded")]
    by_cat: dict[str, list[dict]] = {}
    for o in objects:
        by_cat.setdefault(o["category"], []).append(o)
    options: dict[str, list[dict]] = {c: [] for c in LANGUAGE_CATEGORIES}
    for o in objects:
        cat, attrs = o["category"], o.get("attributes", {})
        same = by_cat[cat]
        ood = not any(d in cat for d in DEMO_CATEGORIES)
        for key, kind in (("color", "color"), ("material", "material")):
            value = attrs.get(key)
            if value == cat:  # "the tape tape"
                continue
            if value and len(same) > 1 and sum(s.get("attributes", {}).get(key) == value for s in same) == 1:
                options[kind].append({"query": f"the {value} {cat}", "target": o["name"]})
            elif value and len(same) == 1 and not ood:
                options[kind].append({"query": f"the {value} {cat}", "target": o["name"]})
        if len(same) == 1:
            options["ood" if ood else "general"].append({"query": cat if not ood else f"the {cat}",
                                                         "target": o["name"]})
        neighbour = _relation(o, same, ground_truth["objects"])
        if neighbour is not None:
            options["relational"].append({"query": f"the {cat} next to the {neighbour['category']}",
                                          "target": o["name"]})
    rng = np.random.default_rng(seed)
    for values in options.values():
        rng.shuffle(values)
    queries, used = [], set()
    k = seed % len(LANGUAGE_CATEGORIES)  # scenes start the cycle at different categories (balanced table)
    order = LANGUAGE_CATEGORIES[k:] + LANGUAGE_CATEGORIES[:k]
    while len(queries) < per_scene and any(options.values()):
        for cat in order:
            while options[cat] and options[cat][0]["target"] in used:
                options[cat].pop(0)
            if options[cat] and len(queries) < per_scene:
                q = options[cat].pop(0)
                used.add(q["target"])
                queries.append({**q, "category": cat})
    return queries
