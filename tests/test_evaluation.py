"""The evaluation harness: resumable sweeps, tables that match the records, query generation."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest

from f3rm_drake.evaluation import harness, tables
from f3rm_drake.evaluation.protocols import fewshot_trials, language_queries, language_sessions

CALLS = []


def fake_trial(spec: dict, out: Path, config) -> dict:
    """Deterministic stand-in for a simulated trial: succeeds on even scene seeds."""
    CALLS.append(spec["id"])
    success = spec["scene"]["seed"] % 2 == 0
    return {**harness._base_record(spec, config), "success": success,
            "reason": "success" if success else "missed"}


def interrupting_trial(spec: dict, out: Path, config) -> dict:
    if len(CALLS) == 3:
        raise KeyboardInterrupt  # the user stops the sweep
    return fake_trial(spec, out, config)


def failing_trial(spec: dict, out: Path, config) -> dict:
    raise RuntimeError("simulated crash")


@pytest.fixture(autouse=True)
def _reset_calls():
    CALLS.clear()


def test_specs_are_replayable():
    specs = fewshot_trials("rgb", scenes=3)
    assert len(specs) == 15 and len({s["id"] for s in specs}) == 15
    assert all(len(s["demo_scenes"]) == 2 and {d["role"] for d in s["demo_scenes"]} == {"demo"} for s in specs)
    assert fewshot_trials("rgb", scenes=3) == specs  # fixed by the arguments
    assert {s["scene"]["seed"] for s in specs}.isdisjoint({d["seed"] for s in specs for d in s["demo_scenes"]})
    assert len(language_sessions("sim-oracle", scenes=10)) == 10


def test_interrupted_sweep_resumes_without_redoing_trials(tmp_path):
    specs = fewshot_trials("density", scenes=2)  # 10 trials
    with pytest.raises(KeyboardInterrupt):
        harness.run_sweep(specs, tmp_path, None, trial_fn=interrupting_trial, prepare=False, progress=False)
    assert len(CALLS) == 3
    done = {s["id"] for s in specs if harness.is_done(tmp_path, s)}
    assert done == set(CALLS)
    CALLS.clear()
    new = harness.run_sweep(specs, tmp_path, None, trial_fn=fake_trial, prepare=False, progress=False)
    assert len(CALLS) == len(specs) - 3 and not set(CALLS) & done
    assert len(new) == len(specs) - 3
    CALLS.clear()
    assert harness.run_sweep(specs, tmp_path, None, trial_fn=fake_trial, prepare=False, progress=False) == []
    assert CALLS == []


def test_errors_are_recorded_and_retried(tmp_path):
    specs = fewshot_trials("rgb", scenes=1, tasks=("mug_lip",))
    (record,) = harness.run_sweep(specs, tmp_path, None, trial_fn=failing_trial, prepare=False, progress=False)
    assert record["status"] == "error" and "simulated crash" in record["error"]
    harness.run_sweep(specs, tmp_path, None, trial_fn=fake_trial, prepare=False, progress=False)
    assert CALLS == [specs[0]["id"]]


def test_parallel_workers_write_every_record(tmp_path):
    specs = fewshot_trials("rgb", scenes=2, tasks=("mug_lip", "mug_handle"))
    new = harness.run_sweep(specs, tmp_path, None, workers=2, trial_fn=fake_trial, prepare=False,
                            progress=False)
    assert sorted(r["id"] for r in new) == sorted(s["id"] for s in specs)
    assert all(harness.is_done(tmp_path, s) for s in specs)


def test_table_counts_match_records(tmp_path):
    for teacher in ("density", "sim-oracle"):
        harness.run_sweep(fewshot_trials(teacher, scenes=3), tmp_path, None, trial_fn=fake_trial,
                          prepare=False, progress=False)
    md = harness.write_tables(tmp_path, "fewshot", skipped={"clip-rn50x64": "skipped: weights missing"})
    records = harness.load_records(tmp_path, "fewshot")
    rows = list(csv.DictReader(io.StringIO((tmp_path / "fewshot.csv").read_text())))
    by_teacher = {r["Teacher"]: r for r in rows}
    for teacher in ("density", "sim-oracle"):
        row = by_teacher[tables.teacher_title(teacher)]
        total = 0
        for task, title in tables.TASK_TITLES.items():
            mine = [r for r in records if r["teacher"] == teacher and r["task"] == task]
            k = sum(r["success"] for r in mine)
            total += k
            assert row[title] == f"{k}/{len(mine)}"
        assert row["Total"] == f"{total}/15"
    assert by_teacher["density"]["Total (paper)"] == "27/50"
    assert by_teacher["sim-oracle (privileged)"]["Total (paper)"] == "-"
    assert "weights missing" in by_teacher["clip-rn50x64"]["Note"]
    assert "privileged" in md and "MIRA" in md


def _object(name, category, color, material, xy):
    X = np.eye(4)
    X[:2, 3] = xy
    return {"name": name, "category": category, "attributes": {"color": color, "material": material},
            "X_WO": X.tolist(), "role": "target"}


def test_language_queries_follow_the_ground_truth():
    gt = {"objects": [_object("mug_0", "mug", "red", "ceramic", (0.4, 0.0)),
                      _object("mug_1", "mug", "blue", "metal", (0.6, 0.2)),
                      _object("screwdriver_0", "screwdriver", "yellow", "plastic", (0.5, -0.2)),
                      _object("bowl_0", "bowl", "green", "ceramic", (0.45, 0.1))]}
    queries = language_queries(gt, per_scene=4)
    assert len(queries) == 4 and len({q["target"] for q in queries}) == 4
    names = {o["name"]: o for o in gt["objects"]}
    for q in queries:
        obj = names[q["target"]]
        assert obj["category"] in q["query"]
        if q["category"] in ("color", "material"):
            assert obj["attributes"][q["category"]] in q["query"]
    assert {"query": "the bowl", "target": "bowl_0", "category": "ood"} in queries
    assert len({q["category"] for q in queries}) == 4  # cycles through the categories
    for q in queries:
        if q["category"] == "relational":  # only for objects whose category is not unique
            assert names[q["target"]]["category"] == "mug" and "next to the" in q["query"]
