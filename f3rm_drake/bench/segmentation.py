"""Text segmentation by a teacher with a text side: 2D (its feature maps) and 3D (a fusion field distilled
from them, rendered at held-out views).

``python -m f3rm_drake.bench segmentation --teacher sim-lseg [--checkpoint P] [--random-init]
[--seeds 30000 30001 30002 30003] [--families ...] [--views 20] [--width 640 --height 360] [--work DIR]
[--scans SCAN ...] [--field] [--field-steps N] [--json PATH]``

Scenes: validation seeds (``teachers.training.split.validation_scenes``: 30000 on, disjoint from the
training split and from every evaluation seed), every family, scanned into ``--work`` (kept and reused),
or ``--scans`` (simulated scans with labels). Classes of a scan: the description of each of its objects
("a red ceramic mug", parts counted as their object) and of the table, robot and background. Each
feature cell takes the class of the pixel it is centred on and is predicted as the class whose text
embedding has the highest cosine with its feature. Numbers: ``accuracy`` (all cells), ``object acc``
(cells of objects), ``mIoU`` (mean over (scan, class) pairs with truth cells of the IoU over the scan's
views), ``object mIoU`` (object classes only), each overall and on the held-out compositions
(``split.HELD_OUT_COLORS`` / ``HELD_OUT_MATERIALS``: objects the sim-lseg teacher never got a target for).

``--field``: a fusion field (``fields.training.train_field``) is distilled from the teacher's features of the
training frames, and its features rendered at the held-out frames (``split_frames``: every 10th) are read the
same way; the 2D row beside it counts the same cells (held-out frames, true surface inside the field's box).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from f3rm_drake.bench.common import print_table
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.teachers.base import FeatureMaps
from f3rm_drake.teachers.training.split import held_out_composition

DEFAULT_SEEDS = (30000, 30001, 30002, 30003)
DEFAULT_WORK = Path("runs/bench-segmentation")


@dataclasses.dataclass
class ScanClasses:
    """The classes of one scan: ``names`` (descriptions), ``lookup`` (label id -> class, -1 none),
    ``is_object`` and ``held_out`` (bool per class)."""

    names: list[str]
    lookup: np.ndarray
    is_object: np.ndarray
    held_out: np.ndarray


def scan_classes(ground_truth: dict) -> ScanClasses:
    """The object-level classes of a scan's ground truth (module doc)."""
    objects = {o["name"]: o for o in ground_truth.get("objects", [])}
    label_class: dict[int, str] = {}
    kind: dict[str, tuple[bool, bool]] = {}
    for key, entry in ground_truth["labels"].items():
        obj = objects.get(entry.get("object"))
        name = obj["description"] if obj is not None else entry["description"]
        label_class[int(key)] = name
        held = obj is not None and held_out_composition(obj.get("attributes", {}), obj["category"]) is not None
        kind[name] = (obj is not None, held)
    names = sorted(kind)
    lookup = np.full(max(label_class) + 1, -1, np.int64)
    for label, name in label_class.items():
        lookup[label] = names.index(name)
    return ScanClasses(names, lookup, np.array([kind[n][0] for n in names]), np.array([kind[n][1] for n in names]))


def cell_truth(dataset: ScanDataset, features: FeatureMaps, frame: int, classes: ScanClasses) -> np.ndarray:
    """(Hf, Wf) class of the pixel each feature cell of ``frame`` is centred on (-1: unlabelled)."""
    rows, cols = dataset.intrinsics.pixel_index(*features.pixel_centres())
    labels = dataset.load_labels(frame)[rows, cols]
    return np.where(labels < len(classes.lookup), classes.lookup[np.minimum(labels, len(classes.lookup) - 1)], -1)


def predict(cells: np.ndarray | torch.Tensor, text: torch.Tensor) -> np.ndarray:
    """(..., D) features, (K, D) unit text embeddings -> (...) index of the most similar text."""
    f = torch.as_tensor(np.asarray(cells, dtype=np.float32))
    return torch.einsum("...d,kd->...k", f, text.float()).argmax(-1).numpy()


def confusion(truth: np.ndarray, predicted: np.ndarray, k: int) -> np.ndarray:
    """(k, k) counts of cells of true class i predicted as j (cells with truth -1 left out)."""
    keep = truth >= 0
    return np.bincount(truth[keep] * k + predicted[keep], minlength=k * k).reshape(k, k)


@dataclasses.dataclass
class Scores:
    """Confusion matrices of scored scans, with their classes; ``metrics()`` reads them (module doc)."""

    scans: list[tuple[np.ndarray, ScanClasses]] = dataclasses.field(default_factory=list)

    def add(self, matrix: np.ndarray, classes: ScanClasses) -> None:
        self.scans.append((matrix, classes))

    def metrics(self) -> dict[str, float | int | None]:
        right = {k: 0 for k in ("all", "object", "held_out")}
        total = dict(right)
        ious: dict[str, list[float]] = {k: [] for k in right}
        for m, c in self.scans:
            rows, cols, diag = m.sum(1), m.sum(0), np.diag(m)
            for key, keep in (("all", np.ones(len(c.names), bool)), ("object", c.is_object),
                              ("held_out", c.held_out)):
                right[key] += int(diag[keep].sum())
                total[key] += int(rows[keep].sum())
                present = keep & (rows > 0)
                ious[key] += list(diag[present] / (rows + cols - diag)[present])
        ratio = lambda a, b: a / b if b else None  # noqa: E731
        mean = lambda x: float(np.mean(x)) if x else None  # noqa: E731
        return {"cells": total["all"], "accuracy": ratio(right["all"], total["all"]),
                "object_accuracy": ratio(right["object"], total["object"]), "mIoU": mean(ious["all"]),
                "object_mIoU": mean(ious["object"]), "held_out_cells": total["held_out"],
                "held_out_accuracy": ratio(right["held_out"], total["held_out"]),
                "held_out_mIoU": mean(ious["held_out"])}


def score_2d(dataset: ScanDataset, features: FeatureMaps, text_encoder, frames=None,
             cell_mask=None) -> tuple[np.ndarray, ScanClasses]:
    """Confusion matrix of the teacher's feature maps of ``frames`` (default all) of a labelled scan;
    ``cell_mask(frame) -> (Hf, Wf) bool`` restricts the cells counted."""
    classes = scan_classes(dataset.ground_truth)
    text = text_encoder(classes.names).float().cpu()
    k = len(classes.names)
    m = np.zeros((k, k), np.int64)
    for i in range(len(dataset)) if frames is None else frames:
        truth = cell_truth(dataset, features, i, classes)
        if cell_mask is not None:
            truth = np.where(cell_mask(i), truth, -1)
        m += confusion(truth, predict(features.features[i], text), k)
    return m, classes


def surface_in_box(dataset: ScanDataset, features: FeatureMaps, box: np.ndarray):
    """``cell_mask(frame)``: cells whose true surface (depth image) lies inside ``box`` (2, 3)."""
    intr = dataset.intrinsics
    u, v = features.pixel_centres()
    rows, cols = intr.pixel_index(u, v)

    def mask(i: int) -> np.ndarray:
        d = dataset.load_depth(i)[rows, cols]
        x = (u - intr.cx) / intr.fx * d
        y = (v - intr.cy) / intr.fy * d
        X = dataset.frames[i].X_WC
        p = np.stack([x, y, d], -1) @ X[:3, :3].T + X[:3, 3]
        return (d > 0) & np.all((p >= box[0]) & (p <= box[1]), -1)

    return mask


def score_3d(dataset: ScanDataset, features: FeatureMaps, text_encoder, steps: int | None = None,
             seed: int = 0) -> tuple[tuple[np.ndarray, ScanClasses], tuple[np.ndarray, ScanClasses], float]:
    """(3D confusion, 2D confusion on the same cells, field seconds): a fusion field distilled from
    ``features`` of the training frames, rendered at the held-out frames (module doc)."""
    from f3rm_drake.fields.fusion import FusionConfig
    from f3rm_drake.fields.training import split_frames, train_field

    _, held = split_frames(len(dataset))
    config = FusionConfig() if steps is None else FusionConfig(steps=steps)
    t0 = time.perf_counter()
    field = train_field(dataset.root, features, "fusion", config=config, evaluate=False, progress=False,
                        seed=seed)
    seconds = time.perf_counter() - t0
    mask = surface_in_box(dataset, features, field.bounds.cpu().numpy())
    u, v = (torch.as_tensor(a, dtype=torch.float32) for a in features.pixel_centres())
    with torch.no_grad():
        rendered = {i: field.render_pixels(dataset.frames[i].X_WC, dataset.intrinsics, u, v,
                                           ("feature",))["feature"].cpu().numpy() for i in held}
    field_maps = dataclasses.replace(features, features=_FrameDict(rendered))
    return (score_2d(dataset, field_maps, text_encoder, held, mask),
            score_2d(dataset, features, text_encoder, held, mask), seconds)


class _FrameDict(dict):
    """Rendered feature grids by frame index, read like ``FeatureMaps.features[i]``."""

    @property
    def shape(self):
        first = next(iter(self.values()))
        return (max(self) + 1, *first.shape)


def ensure_scan(scene: dict, work: Path, views: int, width: int, height: int) -> Path:
    """The scan of validation scene ``scene`` in ``work`` (made with Drake when missing)."""
    from f3rm_drake.scenes.generate import scene_name

    scan = work / scene_name(scene["family"], scene["seed"], scene["num_distractors"], scene["role"])
    if (scan / "ground_truth.json").is_file():
        return scan
    from f3rm_drake.systems.scan import run_scan
    from f3rm_drake.systems.scene_settle import generate_settled_scene

    scene_dir = generate_settled_scene(scene["family"], scene["seed"], num_distractors=scene["num_distractors"],
                                       out_dir=work / ".scenes" / scan.name, role=scene["role"])
    return run_scan(scene_dir, scan, views=views, width=width, height=height, overwrite=True, progress=False)


def _row(name: str, m: dict) -> dict:
    pct = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
    return {"scans": name, "cells": m["cells"], "accuracy %": pct(m["accuracy"]),
            "object acc %": pct(m["object_accuracy"]), "mIoU %": pct(m["mIoU"]),
            "object mIoU %": pct(m["object_mIoU"]), "held-out cells": m["held_out_cells"],
            "held-out acc %": pct(m["held_out_accuracy"]), "held-out mIoU %": pct(m["held_out_mIoU"])}


def parse_args(argv: list[str]) -> argparse.Namespace:
    from f3rm_drake.teachers.training.split import TRAIN_FAMILIES

    p = argparse.ArgumentParser(prog="python -m f3rm_drake.bench segmentation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", default="sim-lseg", help="teacher with a text side")
    p.add_argument("--checkpoint", default=None, help="teacher weights (docs/teachers.md#weights)")
    p.add_argument("--random-init", action="store_true", help="random teacher weights (a chance baseline)")
    p.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS), help="validation seeds")
    p.add_argument("--families", nargs="+", default=list(TRAIN_FAMILIES), help="scene families")
    p.add_argument("--views", type=int, default=20, help="views per scan made here")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--work", type=Path, default=DEFAULT_WORK, help="where scans are made and kept")
    p.add_argument("--scans", nargs="+", type=Path, default=None, help="score these labelled scans instead")
    p.add_argument("--field", action="store_true", help="also the 3D read from a fusion field")
    p.add_argument("--field-steps", type=int, default=None, help="fusion distillation steps (default: its own)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for torch")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    return p.parse_args(argv)


def main(argv: list[str]) -> int:
    from f3rm_drake.teachers import extract_features, get_text_encoder
    from f3rm_drake.teachers.training.split import validation_scenes

    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    kwargs = {"checkpoint": args.checkpoint, "random_init": args.random_init}
    text_encoder = get_text_encoder(args.teacher, **kwargs)
    if args.scans:
        scans = list(args.scans)
    else:
        scenes = validation_scenes(args.seeds, args.families)
        scans = [ensure_scan(s, args.work, args.views, args.width, args.height) for s in scenes]
    by_family: dict[str, Scores] = {}
    total, total3, total2_same = Scores(), Scores(), Scores()
    t_features = t_field = 0.0
    for path in scans:
        dataset = ScanDataset.load(path, cache_mb=0)
        if not dataset.has_labels:
            raise ValueError(f"scan {path} has no label images: the benchmark needs a simulated scan")
        t0 = time.perf_counter()
        features = extract_features(dataset, args.teacher, progress=False, **kwargs)
        t_features += time.perf_counter() - t0
        m, classes = score_2d(dataset, features, text_encoder)
        scene = (dataset.ground_truth or {}).get("scene") or {}
        family = scene.get("task_family", scene.get("family", path.name))
        by_family.setdefault(family, Scores()).add(m, classes)
        total.add(m, classes)
        if args.field:
            (m3, c3), (m2, c2), seconds = score_3d(dataset, features, text_encoder, args.field_steps)
            total3.add(m3, c3)
            total2_same.add(m2, c2)
            t_field += seconds
    name = f"{args.teacher}" + (" (random weights)" if args.random_init else "") + \
        (f" {args.checkpoint}" if args.checkpoint else "")
    print(f"text segmentation, {name}: {len(scans)} scans; features {t_features:.0f} s")
    rows = [_row(f, s.metrics()) for f, s in sorted(by_family.items())] + [_row("all", total.metrics())]
    print_table(rows, "2D: teacher feature maps, every view")
    out = {"teacher": args.teacher, "checkpoint": args.checkpoint, "random_init": args.random_init,
           "scans": [str(s) for s in scans], "2d": total.metrics(),
           "2d_by_family": {f: s.metrics() for f, s in by_family.items()}}
    if args.field:
        print_table([_row("2D, same cells", total2_same.metrics()), _row("3D fusion field", total3.metrics())],
                    f"3D: fusion field rendered at held-out views (fields {t_field:.0f} s)")
        out.update({"3d": total3.metrics(), "2d_same_cells": total2_same.metrics()})
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0
