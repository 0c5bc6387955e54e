"""Wilson intervals, the exact McNemar test and ``f3rm-drake compare`` on records of two runs."""

from __future__ import annotations

import math
import re

import pytest

from f3rm_drake.cli import main
from f3rm_drake.evaluation import harness
from f3rm_drake.evaluation.protocols import fewshot_trials, language_sessions
from f3rm_drake.evaluation.statistics import mcnemar_exact, wilson_interval

Z95 = 1.959963984540054  # the 97.5 % quantile of the standard normal
Z99 = 2.5758293035489004  # the 99.5 % one


def closed_form_wilson(k: int, n: int, z: float) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k,n", [(44, 50), (27, 50), (11, 50), (1, 10), (5, 10), (7, 9), (3, 200)])
def test_wilson_interval_is_the_closed_formula(k, n):
    assert wilson_interval(k, n) == pytest.approx(closed_form_wilson(k, n, Z95), abs=1e-12)
    assert wilson_interval(k, n, confidence=0.99) == pytest.approx(closed_form_wilson(k, n, Z99), abs=1e-12)
    low, high = wilson_interval(k, n)
    assert low < k / n < high


def test_wilson_interval_on_known_counts():
    assert wilson_interval(44, 50) == pytest.approx((0.761952, 0.943824), abs=1e-6)
    assert wilson_interval(27, 50) == pytest.approx((0.403989, 0.670303), abs=1e-6)
    assert wilson_interval(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-6)


def test_wilson_interval_edges():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.277533), abs=1e-6)
    assert wilson_interval(10, 10) == pytest.approx((0.722467, 1.0), abs=1e-6)
    assert wilson_interval(0, 10)[0] >= 0.0 and wilson_interval(10, 10)[1] <= 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)


@pytest.mark.parametrize("b,c,p", [(1, 9, 22 / 1024), (9, 1, 0.021484375), (5, 5, 1.0), (0, 0, 1.0),
                                   (0, 6, 0.03125), (6, 0, 0.03125), (1, 6, 0.125), (3, 4, 1.0)])
def test_mcnemar_exact_on_known_counts(b, c, p):
    assert mcnemar_exact(b, c) == pytest.approx(p, abs=1e-15)


@pytest.mark.parametrize("b,c", [(0, 1), (2, 7), (4, 11), (12, 30), (20, 21)])
def test_mcnemar_exact_is_twice_the_binomial_tail(b, c):
    n = b + c
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2 ** n
    assert mcnemar_exact(b, c) == pytest.approx(min(1.0, 2 * tail), rel=1e-12)


def _sweep(out, specs, successes: set[int], reason: str = "missed") -> None:
    """Finished records of ``specs``: the ones at the indices in ``successes`` succeeded."""
    index = {s["id"]: i for i, s in enumerate(specs)}

    def trial(spec, out, config):
        ok = index[spec["id"]] in successes
        return {**harness._base_record(spec, config), "success": ok, "reason": "success" if ok else reason}

    harness.run_sweep(specs, out, None, trial_fn=trial, prepare=False, progress=False)


def _compare(capsys, *args) -> str:
    assert main(["compare", *map(str, args)]) == 0
    return capsys.readouterr().out


def test_compare_pairs_two_runs_trial_by_trial(tmp_path, capsys):
    specs = fewshot_trials("density", scenes=3)  # 15 trials
    _sweep(tmp_path / "a", specs, {0, 1, 2, 3, 7})
    _sweep(tmp_path / "b", specs[:14], {0, 1, 2, 3, 8, 9, 10, 11, 12, 13}, reason="collision")  # 14: only in A
    text = _compare(capsys, tmp_path / "a", tmp_path / "b")
    assert "fewshot: 14 paired trials (1 only in A, 0 only in B: left out)" in text
    assert re.search(r"^A .*/a: 5/14 \[\d+-\d+ %\]$", text, re.MULTILINE)
    assert re.search(r"^B .*/b: 10/14 \[\d+-\d+ %\]$", text, re.MULTILINE)
    assert "b (only A succeeded) = 1, c (only B succeeded) = 6, exact McNemar p = 0.125" in text
    changed = re.findall(r"^  (\S+): (.*)$", text, re.MULTILINE)
    assert changed == sorted([(specs[7]["id"], "success (success) -> failure (collision)")] + [
        (specs[i]["id"], "failure (missed) -> success (success)") for i in range(8, 14)])
    # the one teacher of both runs named: the same pairs
    assert _compare(capsys, tmp_path / "a", tmp_path / "b", "--teacher", "density").splitlines()[3:] == \
        text.splitlines()[3:]


def test_compare_pairs_two_teachers_of_one_run_by_scene(tmp_path, capsys):
    tasks = ("mug_lip", "mug_handle")
    _sweep(tmp_path, fewshot_trials("density", scenes=2, tasks=tasks), {0, 1})
    _sweep(tmp_path, fewshot_trials("rgb", scenes=2, tasks=tasks), {1, 2, 3})
    text = _compare(capsys, tmp_path, "--teacher", "density", "--teacher", "rgb")
    assert "fewshot: 4 paired trials (0 only in A, 0 only in B: left out)" in text
    assert "b (only A succeeded) = 1, c (only B succeeded) = 2, exact McNemar p = 1" in text
    changed = re.findall(r"^  (\S+): (.*)$", text, re.MULTILINE)
    assert changed == [("fewshot/mug_handle/000", "failure (missed) -> success (success)"),
                       ("fewshot/mug_handle/001", "failure (missed) -> success (success)"),
                       ("fewshot/mug_lip/000", "success (success) -> failure (missed)")]


def _language_sweep(out, teacher: str, succeeds) -> None:
    def session(spec, out, config):
        i = spec["scene"]["seed"]
        queries = [{"query": f"q{j}", "target": f"o{j}", "category": "color", "teacher": teacher,
                    "success": succeeds(i, j), "reason": "success" if succeeds(i, j) else "not in bin"}
                   for j in range(3)]
        return {**harness._base_record(spec, config), "queries": queries,
                "success": sum(q["success"] for q in queries), "reason": "3 queries"}

    harness.run_sweep(language_sessions(teacher, scenes=2), out, None, trial_fn=session, prepare=False,
                      progress=False)


def test_compare_pairs_language_queries_by_session_and_text(tmp_path, capsys):
    seed0 = language_sessions("sim-oracle", 1)[0]["scene"]["seed"]
    _language_sweep(tmp_path / "a", "sim-oracle", lambda i, j: j == 0)
    _language_sweep(tmp_path / "b", "sim-oracle", lambda i, j: j == 0 or (i == seed0 and j == 2))
    text = _compare(capsys, tmp_path / "a", tmp_path / "b", "--protocol", "language")
    assert "language: 6 paired trials (0 only in A, 0 only in B: left out)" in text  # 2 sessions x 3 queries
    assert "A " in text and ": 2/6 [" in text and ": 3/6 [" in text
    assert "b (only A succeeded) = 0, c (only B succeeded) = 1, exact McNemar p = 1" in text
    assert "  language/sim-oracle/000: q2: failure (not in bin) -> success (success)" in text


def test_compare_needs_two_runs(tmp_path, capsys):
    _sweep(tmp_path, fewshot_trials("density", scenes=1, tasks=("mug_lip",)), set())
    assert main(["compare", str(tmp_path)]) == 2
    assert "one directory and two --teacher" in capsys.readouterr().err
    assert main(["compare", str(tmp_path), "--teacher", "density", "--teacher", "rgb"]) == 2
    assert "no fewshot trial" in capsys.readouterr().err
