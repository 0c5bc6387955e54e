"""The text segmentation benchmark (``f3rm_drake.bench.segmentation``): a perfect teacher (the privileged
sim-oracle) scores near 100 %, random features near chance, and held-out compositions are counted apart.
Tiny synthetic labelled scans (``test_lseg.write_scan``); the real MiniLM text encoder."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from f3rm_drake.bench import segmentation
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.teachers import extract_features
from f3rm_drake.teachers.oracle import MiniLMTextEncoder
from tests.teachers.test_lseg import write_scan


@pytest.fixture(scope="module")
def minilm():
    return MiniLMTextEncoder("cpu")


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    root = tmp_path_factory.mktemp("segmentation")
    return ScanDataset.load(write_scan(root / "scan", colours=("red", "yellow", "blue"), n=12, seed=4), cache_mb=0)


def scores_of(dataset, features, text):
    s = segmentation.Scores()
    s.add(*segmentation.score_2d(dataset, features, text))
    return s.metrics()


def test_the_privileged_oracle_scores_near_perfect(scan, minilm):
    m = scores_of(scan, extract_features(scan, "sim-oracle", progress=False), minilm)
    # boundary cells of the 2-3 cell wide mugs average two descriptions (patch_average)
    assert m["accuracy"] > 0.95 and m["object_accuracy"] > 0.85 and m["mIoU"] > 0.85


def test_random_features_score_near_chance(scan, minilm):
    oracle = extract_features(scan, "sim-oracle", progress=False)
    rng = np.random.default_rng(0)
    noise = rng.standard_normal(oracle.features.shape).astype(np.float32)
    m = scores_of(scan, dataclasses.replace(oracle, features=noise), minilm)
    chance = 1 / 5  # background, table, three mugs (the text embeddings are not spread evenly, so not exact)
    assert abs(m["accuracy"] - chance) < 0.1 and abs(m["object_accuracy"] - chance) < 0.1
    assert m["mIoU"] < 0.2


def test_held_out_compositions_are_scored_apart(scan, minilm):
    classes = segmentation.scan_classes(scan.ground_truth)
    assert [n for n, h in zip(classes.names, classes.held_out) if h] == ["a blue ceramic mug"]  # HELD_OUT_COLORS
    assert classes.is_object.sum() == 3 and not classes.is_object[classes.names.index("a wooden table")]
    oracle = extract_features(scan, "sim-oracle", progress=False)
    m = scores_of(scan, oracle, minilm)
    assert 0 < m["held_out_cells"] < m["cells"] and m["held_out_accuracy"] > 0.9
    # a teacher that calls every held-out cell the table fails only the held-out numbers
    table = minilm(["a wooden table"]).numpy()[0]
    truth = np.stack([segmentation.cell_truth(scan, oracle, i, classes) for i in range(len(scan))])
    blue = classes.names.index("a blue ceramic mug")
    wrong = np.where((truth == blue)[..., None], table, np.asarray(oracle.features, dtype=np.float32))
    m2 = scores_of(scan, dataclasses.replace(oracle, features=wrong), minilm)
    assert m2["held_out_accuracy"] == 0 and m2["accuracy"] > 0.8
