"""The training split of ``sim-lseg``: which scenes it learns from and which compositions it never sees.

Training scenes have seeds from ``TRAIN_SEED0`` (20000), far from every evaluation seed (demo
scenes 0-1, few-shot 100+, language 500+, the second set few-shot 1000-1009 and language
1500-1509; ``f3rm_drake.evaluation.protocols``), in every scene family, with
``TRAIN_DISTRACTORS`` distractors cycling by seed. Validation scenes (``VALIDATION_SEED0`` =
30000 on, 3 distractors as in evaluation) are disjoint from both: the segmentation benchmark
(``python -m f3rm_drake.bench segmentation``) measures the teacher on them. Objects whose (colour, category) or
(material, category) is in ``HELD_OUT_COLORS`` / ``HELD_OUT_MATERIALS`` get no training target
(their pixels are ignored by the loss and their descriptions are not negatives), so queries about
them measure open-vocabulary generalisation.
"""

from __future__ import annotations

from f3rm_drake.scenes import SCENE_FAMILIES

#: First seed of the training scenes; ``MAX_TRAIN_SCENES`` seeds from here are reserved for training.
TRAIN_SEED0 = 20000
MAX_TRAIN_SCENES = 10000
#: First seed of the validation scenes (held out from training and from every evaluation protocol).
VALIDATION_SEED0 = TRAIN_SEED0 + MAX_TRAIN_SCENES
MAX_VALIDATION_SCENES = 1000
#: Distractor counts of training scenes, cycled by seed (evaluation scenes have 3).
TRAIN_DISTRACTORS = (2, 3, 4, 5)
#: Every scene family, distractor pools included (the language family adds the OOD objects).
TRAIN_FAMILIES = SCENE_FAMILIES

#: (colour, object category) pairs never given a training target.
HELD_OUT_COLORS = (("blue", "mug"), ("pink", "caterpillar"), ("red", "screwdriver"), ("green", "cup"))
#: (material, object category) pairs never given a training target.
HELD_OUT_MATERIALS = (("glass", "mug"), ("wood", "screwdriver"), ("metal", "bowl"))


def training_scenes(count: int, families=TRAIN_FAMILIES, first: int = 0) -> list[dict]:
    """Scene specs (family, seed, role "test", num_distractors) of training scenes ``first`` ..
    ``first + count - 1`` of each family; ValueError outside the reserved seeds."""
    if count < 0 or first < 0 or first + count > MAX_TRAIN_SCENES:
        raise ValueError(f"training scenes are numbered 0..{MAX_TRAIN_SCENES - 1} (seeds {TRAIN_SEED0}.."
                         f"{TRAIN_SEED0 + MAX_TRAIN_SCENES - 1}); got first {first}, count {count}")
    unknown = [f for f in families if f not in SCENE_FAMILIES]
    if unknown:
        raise ValueError(f"unknown scene families {unknown}; valid: {', '.join(SCENE_FAMILIES)}")
    seeds = range(TRAIN_SEED0 + first, TRAIN_SEED0 + first + count)
    return [{"family": f, "seed": s, "role": "test",
             "num_distractors": TRAIN_DISTRACTORS[s % len(TRAIN_DISTRACTORS)]} for f in families for s in seeds]


def is_training_seed(seed: int) -> bool:
    """True for seeds of the training split (never an evaluation seed)."""
    return TRAIN_SEED0 <= seed < TRAIN_SEED0 + MAX_TRAIN_SCENES


def is_validation_seed(seed: int) -> bool:
    """True for seeds of the validation scenes (neither trained on nor an evaluation seed)."""
    return VALIDATION_SEED0 <= seed < VALIDATION_SEED0 + MAX_VALIDATION_SCENES


def validation_scenes(seeds, families=TRAIN_FAMILIES) -> list[dict]:
    """Scene specs (family, seed, role "test", 3 distractors) of validation seeds ``seeds`` in each family;
    ValueError for a seed outside the validation range."""
    bad = [s for s in seeds if not is_validation_seed(int(s))]
    if bad:
        raise ValueError(f"seeds {bad} are not validation seeds ({VALIDATION_SEED0}.."
                         f"{VALIDATION_SEED0 + MAX_VALIDATION_SCENES - 1}, disjoint from training and evaluation)")
    unknown = [f for f in families if f not in SCENE_FAMILIES]
    if unknown:
        raise ValueError(f"unknown scene families {unknown}; valid: {', '.join(SCENE_FAMILIES)}")
    return [{"family": f, "seed": int(s), "role": "test", "num_distractors": 3} for f in families for s in seeds]


def check_training_scene(scene: dict | None, where: str) -> None:
    """ValueError unless ``scene`` (a ground truth's ``scene`` entry) is a training scene: the teacher
    must never learn from an evaluation scene."""
    seed = (scene or {}).get("seed")
    if not isinstance(seed, int) or not is_training_seed(seed):
        raise ValueError(f"{where} is not a training scene (seed {seed!r}; training seeds are "
                         f"{TRAIN_SEED0}..{TRAIN_SEED0 + MAX_TRAIN_SCENES - 1}, disjoint from every evaluation seed)")


def held_out_composition(attributes: dict, category: str) -> str | None:
    """"colour X category" / "material X category" when the object is a held-out composition, else None."""
    if (attributes.get("color"), category) in HELD_OUT_COLORS:
        return f"colour {attributes['color']} {category}"
    if (attributes.get("material"), category) in HELD_OUT_MATERIALS:
        return f"material {attributes['material']} {category}"
    return None


def held_out_table() -> dict:
    """The held-out compositions as JSON (data set manifests and checkpoints record them)."""
    return {"colors": [list(p) for p in HELD_OUT_COLORS], "materials": [list(p) for p in HELD_OUT_MATERIALS]}
