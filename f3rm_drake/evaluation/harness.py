"""Runs trial specs (``protocols``) resumably, in worker processes here or as tasks on a Ray cluster
(``cluster``), and writes the tables.

Layout of an evaluation directory::

    <out>/scenes/<scene>/          generated scenes (fixed by family, seed, role, distractors)
    <out>/scans/<scene>/           scans, their feature caches and fields (shared by teachers)
    <out>/trials/<spec id>.json    one record per trial (language: per scene session), atomic
    <out>/<protocol>.md, .csv      the paper-style table, rebuilt from the records

A spec whose record says ``"status": "done"`` is never run again, so an
interrupted sweep continues where it stopped; a trial that raised is
recorded with ``"status": "error"`` and retried on the next run.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import multiprocessing
import os
import time
import traceback
from pathlib import Path
from typing import Callable, Iterator

from tqdm import tqdm

from f3rm_drake.config import FIELDS, PipelineConfig, to_dict
from f3rm_drake.evaluation import cluster, tables
from f3rm_drake.evaluation.cluster import RayConfig, TaskFailure
from f3rm_drake.evaluation.judging import judged_task, object_in_bin
from f3rm_drake.evaluation.protocols import LANGUAGE_TASKS, language_queries, scene_name
from f3rm_drake.io import atomic_write_bytes, atomic_write_json, read_json

RECORD_FORMAT = "f3rm-drake-trial"
RECORD_VERSION = 1

TrialFn = Callable[[dict, Path, object], dict]
#: Where calls run: an int, that many processes on this machine (1: this process), or a Ray cluster.
Workers = int | RayConfig


def record_path(out: Path, spec: dict) -> Path:
    return Path(out) / "trials" / f"{spec['id']}.json"


def finished_record(out: Path, spec: dict) -> dict | None:
    """The record of ``spec`` in ``out`` if its trial finished, else None."""
    path = record_path(out, spec)
    if not path.is_file():
        return None
    try:
        record = read_json(path)
    except ValueError:  # a torn file cannot happen (atomic writes) but is simply redone
        return None
    return record if record.get("status") == "done" else None


def is_done(out: Path, spec: dict) -> bool:
    return finished_record(out, spec) is not None


#: ``PipelineConfig`` settings that do not change a trial's outcome (free to differ on resume). The device is
#: compared by what it decides: the hash grid backend (``hash_backend`` in the record).
UNCOMPARED_SETTINGS = ("device", "progress")
#: The inference settings a protocol does not use.
UNUSED_SETTINGS = {"fewshot": "language", "language": "fewshot"}


def _comparable(settings: dict, protocol: str) -> dict:
    unused_field = next(f for f in FIELDS if f != settings.get("field"))  # the other field kind's config
    out = {k: v for k, v in settings.items()
           if k not in (*UNCOMPARED_SETTINGS, UNUSED_SETTINGS.get(protocol), unused_field)}
    for kind in FIELDS:  # compared as the backend it resolves to ("auto" is torch on a CPU)
        if isinstance(out.get(kind), dict):
            out[kind] = {k: v for k, v in out[kind].items() if k != "hash_backend"}
    return out


def settings_conflict(out: Path, specs: list[dict], config: PipelineConfig | None) -> str | None:
    """Why the finished records of ``specs`` in ``out`` were made with settings other than ``config``
    (the first difference found), or None: one table must not mix settings (no ``config``: stand-in
    trials, nothing to compare)."""
    if config is None:
        return None
    settings = to_dict(config.resolved())
    backend = {"hash_backend": config.hash_backend()}
    for spec in specs:
        record = finished_record(out, spec)
        if record is None:
            continue
        mine = {**_comparable(settings, spec["protocol"]), **backend}
        theirs = {**_comparable(record.get("pipeline", {}), spec["protocol"]),
                  **{k: record.get(k, "torch") for k in backend}}
        key = _first_difference(theirs, mine)
        if key is not None:
            return (f"{record_path(out, spec)} was made with {_setting(key, theirs)}, this run has "
                    f"{_setting(key, mine)}: use another --out for other settings (finished trials are "
                    f"never redone, so one directory holds one setting)" + _BACKEND_HINT * (key == "hash_backend"))
    return None


def _first_difference(a: dict, b: dict, where: str = "") -> str | None:
    """The first dotted key (sorted, depth first) whose value differs between ``a`` and ``b``, or None."""
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key, _UNSET), b.get(key, _UNSET)
        if isinstance(x, dict) and isinstance(y, dict):
            sub = _first_difference(x, y, f"{where}{key}.")
            if sub is not None:
                return sub
        elif x != y:
            return f"{where}{key}"
    return None


_UNSET = object()
_BACKEND_HINT = ("; the device picks the hash grids (tiny-cuda-nn on a GPU that has it): the field setting "
                 "hash_backend=torch keeps PyTorch grids")


def _setting(key: str, settings: dict) -> str:
    value = settings
    for part in key.split("."):
        value = value.get(part, _UNSET) if isinstance(value, dict) else _UNSET
    return f"{key} unset (its default)" if value is _UNSET else f"{key}={json.dumps(value)}"


def ensure_scene(spec: dict, out: Path) -> Path:
    """The generated scene of a scene spec under ``<out>/scenes`` (made once)."""
    from f3rm_drake.systems.scene_settle import generate_settled_scene

    path = Path(out) / "scenes" / scene_name(spec)
    if not (path / "scene.json").is_file():
        generate_settled_scene(spec["family"], seed=spec["seed"], num_distractors=spec["num_distractors"],
                               role=spec["role"], out_dir=path)
    return path


def ensure_scan(spec: dict, out: Path, config, times):
    """Scene, scan and field of a scene spec (each made once); returns (scan dir, field)."""
    from f3rm_drake.systems.pipeline import learn_field

    scan = _ensure_scan_dir(spec, out, config, times)
    return scan, learn_field(scan, config, times)


def _ensure_scan_dir(spec: dict, out: Path, config, times) -> Path:
    from f3rm_drake.systems.pipeline import scan_scene

    return scan_scene(ensure_scene(spec, out), Path(out) / "scans" / scene_name(spec), config, times)


def ensure_demo_task(task: str, demo_specs: list[dict], out: Path, config, times):
    """The task embedding of ``task`` from the demo scene specs (each scanned once; ``demo_task`` reads their
    fields)."""
    from f3rm_drake.systems.pipeline import demo_task

    return demo_task(task, [_ensure_scan_dir(d, out, config, times) for d in demo_specs], config, times)


def _base_record(spec: dict, config: PipelineConfig | None) -> dict:
    settings = {} if config is None else {"pipeline": to_dict(config.resolved()), "hash_backend": config.hash_backend()}
    return {"format": RECORD_FORMAT, "version": RECORD_VERSION, "status": "done", **spec, **settings}


def run_fewshot_trial(spec: dict, out: Path, config) -> dict:
    """Scan + field of the test scene, task from the two demo scenes, infer, execute."""
    from f3rm_drake.systems.pipeline import StageTimes, execute, infer_demo_grasps

    times = StageTimes()
    scan, field = ensure_scan(spec["scene"], out, config, times)
    task = ensure_demo_task(spec["task"], spec["demo_scenes"], out, config, times)
    result = infer_demo_grasps(field, task, config, times)
    outcome = execute(scan, result, spec["task"], config, times)
    return {**_base_record(spec, config), "success": outcome.success, "reason": outcome.reason,
            "target": outcome.target, "num_candidates": len(result.grasps), "inference_reason": result.reason,
            "path": result.path,
            "outcome": outcome.to_json(), "stage_seconds": dict(times)}


def run_language_session(spec: dict, out: Path, config) -> dict:
    """One scene, its generated queries in a row (no rescanning); each grasped object goes to the bin.

    A query succeeds when its target was lifted and held (any part, unless the
    query names one: ``judged_task``) and then lies in the bin (paper Sec. 4.3)."""
    from f3rm_drake.systems.execution import Trial, TrialScene
    from f3rm_drake.systems.pipeline import StageTimes, infer_text_grasps
    from f3rm_drake.teachers import get_text_encoder

    times = StageTimes()
    scan, field = ensure_scan(spec["scene"], out, config, times)
    tasks = [ensure_demo_task(t, spec["demo_scenes"][t], out, config, times) for t in LANGUAGE_TASKS]
    scene = TrialScene.from_directory(scan)
    queries = language_queries(scene.ground_truth, spec.get("queries_per_scene", 5), spec["scene"]["seed"])
    encoder = get_text_encoder(config.teacher, device=config.device)
    trial = Trial(scene, config.execution)
    results = []
    for q in queries:
        result = infer_text_grasps(field, tasks, q["query"], config, times, encoder)
        judge = judged_task(q["query"], result.task)
        outcome = trial.grasp([g["X_WG"] for g in result.grasps], judge, q["target"])
        times.add("planning", outcome.timings.get("planning", 0.0))
        times.add("execution", outcome.timings.get("execution", 0.0))
        bin_drop, in_bin = None, False
        if outcome.held_objects:
            t0 = time.perf_counter()
            bin_drop = trial.drop_in_bin(outcome.held_objects)
            trial.station.advance_to(trial.station.time() + 1.0)
            in_bin = object_in_bin(trial.object_poses()[q["target"]].translation())
            times.add("execution", time.perf_counter() - t0)
        trial.finish_station()
        success = outcome.success and in_bin
        reason = outcome.reason if not outcome.success else ("success" if in_bin else "not in bin")
        results.append({**q, "teacher": spec["teacher"], "success": success, "reason": reason,
                        "judged_as": judge, "retrieved_task": result.task, "retrieval": result.retrieval,
                        "path": result.path,
                        "num_candidates": len(result.grasps),
                        "inference_reason": result.reason, "bin_drop": bin_drop, "in_bin": in_bin,
                        "outcome": outcome.to_json()})
    return {**_base_record(spec, config), "queries": results, "stage_seconds": dict(times),
            "success": sum(r["success"] for r in results), "reason": f"{len(results)} queries"}


def run_trial(spec: dict, out: Path, config) -> dict:
    """Dispatches on the spec's protocol."""
    fn = {"fewshot": run_fewshot_trial, "language": run_language_session}[spec["protocol"]]
    return fn(spec, Path(out), config)


def _error_record(spec: dict, error: str, trace: str) -> dict:
    return {"format": RECORD_FORMAT, "version": RECORD_VERSION, **spec, "status": "error", "success": False,
            "reason": "error", "error": error, "traceback": trace}


def _run_safely(trial_fn: TrialFn, spec: dict, out: Path, config) -> dict:
    t0 = time.perf_counter()
    try:
        record = trial_fn(spec, out, config)
    except Exception as e:  # recorded and retried on the next run
        record = _error_record(spec, f"{type(e).__name__}: {e}", traceback.format_exc())
    record["wall_seconds"] = time.perf_counter() - t0
    return record


def demo_scenes_of(specs: list[dict]) -> list[dict]:
    """The demo scenes of ``specs``, each once, in order."""
    demos = {}
    for spec in specs:
        d = spec["demo_scenes"]
        for s in (d if isinstance(d, list) else [x for v in d.values() for x in v]):
            demos.setdefault(scene_name(s), s)
    return list(demos.values())


def prepare_scene(scene: dict, out: Path, configs: list) -> dict:
    """The scene, scan, and each config's teacher features and field of a scene spec under ``out`` (what is
    there already is kept); returns ``{"scene": name, "status": "done" | "error", "seconds"}``, an error
    with its message and traceback."""
    from f3rm_drake.systems.pipeline import StageTimes

    t0 = time.perf_counter()
    result = {"scene": scene_name(scene), "status": "done"}
    try:
        for config in configs:
            ensure_scan(scene, out, config, StageTimes())
    except Exception as e:
        result.update(status="error", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    return {**result, "seconds": time.perf_counter() - t0}


def prepare_scenes(scenes: list[dict], out: str | Path, configs: list, workers: Workers = 1,
                   progress: bool = True) -> list[dict]:
    """``prepare_scene`` of each scene spec, one call each where ``workers`` says (``run_sweep``; a Ray cluster
    within ``workers_connected``); returns their results in the order they finished (a lost Ray task's as
    an error)."""
    out = Path(out)
    calls = [(scene, out, configs) for scene in scenes]
    results = []
    with tqdm(total=len(calls), desc="scenes", disable=not progress or not calls) as bar:
        for i, result in _results(prepare_scene, calls, workers):
            if isinstance(result, TaskFailure):
                result = {"scene": scene_name(scenes[i]), "status": "error", "error": result.error,
                          "traceback": result.traceback}
            results.append(result)
            bar.update()
    return results


def threads_per_worker(workers: int) -> int:
    """The CPU cores of this process divided among ``workers`` (at least 1)."""
    return max(1, len(os.sched_getaffinity(0)) // max(1, workers))


def _init_worker(threads: int) -> None:
    import torch

    # two workers of two torch threads each on two cores made language inference 9x slower
    # (105 s against 12 s per query; docs/notes/2026-12-17-worker-threads-fit-retrieval.md)
    torch.set_num_threads(threads)


def _init_pool_worker(threads: int) -> None:
    cluster.stop_with_parent()  # a killed sweep takes its workers with it
    _init_worker(threads)


@contextlib.contextmanager
def workers_connected(workers: Workers, out: str | Path) -> Iterator[None]:
    """For a Ray cluster: this process connected to it as its driver for the block, once the cluster is
    checked to share ``out`` (``cluster.check_shared_directory``); for processes here, nothing to do."""
    if not isinstance(workers, RayConfig):
        yield
        return
    with cluster.connected(workers.address):
        cluster.check_shared_directory(out, workers)
        yield


def _results(fn: Callable, calls: list[tuple], workers: Workers) -> Iterator[tuple[int, object]]:
    """``(i, fn(*calls[i]))`` for each call as it finishes: in this process (``workers`` 1), each in a fresh
    spawn process with its share of the cores as torch threads (``workers`` > 1), or each a Ray task on the
    cluster this process is connected to (a lost task's result a ``cluster.TaskFailure``)."""
    if isinstance(workers, RayConfig):
        yield from cluster.run_tasks(fn, calls, workers, _init_worker, (workers.threads(),))
    elif workers <= 1:
        for i, call in enumerate(calls):
            yield i, fn(*call)
    else:
        # a fresh process per call: a worker's memory grows from trial to trial (one reached
        # 9 GB after ~17 trials and was killed for memory), and a crash then costs one trial
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx, max_tasks_per_child=1,
                                                    initializer=_init_pool_worker,
                                                    initargs=(threads_per_worker(workers),)) as pool:
            futures = {pool.submit(fn, *call): i for i, call in enumerate(calls)}
            try:
                for future in concurrent.futures.as_completed(futures):
                    yield futures[future], future.result()
            except concurrent.futures.process.BrokenProcessPool as e:
                raise RuntimeError(f"a worker process died ({e}; out of memory?); what finished is kept: "
                                   f"rerun the same command to continue") from e


def run_sweep(specs: list[dict], out: str | Path, config, workers: Workers = 1, trial_fn: TrialFn = run_trial,
              prepare: bool = True, progress: bool = True) -> list[dict]:
    """Runs every spec without a finished record and writes each record atomically, here, as it finishes;
    returns the new records. The demo scenes' scans and fields are made first (``prepare``), once, for
    every trial to read. ``workers``: 1, the trials run in this process; more, each in a fresh spawn
    process with its share of the cores as torch threads; a ``RayConfig``, each a Ray task on that
    cluster (a trial whose node is lost is retried there, then recorded as an error with Ray's traceback)."""
    out = Path(out)
    conflict = settings_conflict(out, specs, config)
    if conflict:
        raise ValueError(conflict)
    pending = [s for s in specs if not is_done(out, s)]
    if not pending:
        return []
    new = []
    with workers_connected(workers, out):
        if prepare:
            failed = [r for r in prepare_scenes(demo_scenes_of(pending), out, [config], workers, progress)
                      if r["status"] == "error"]
            if failed:
                raise RuntimeError(f"demo scene {failed[0]['scene']} could not be made, so no trial ran "
                                   f"({len(failed)} failed): {failed[0]['error']}\n{failed[0]['traceback']}")
        calls = [(trial_fn, spec, out, config) for spec in pending]
        with tqdm(total=len(calls), desc="trials", disable=not progress) as bar:
            for i, record in _results(_run_safely, calls, workers):
                if isinstance(record, TaskFailure):
                    record = _error_record(pending[i], record.error, record.traceback)
                atomic_write_json(record_path(out, pending[i]), record)
                new.append(record)
                bar.update()
    return new


def load_records(out: str | Path, protocol: str) -> list[dict]:
    """Finished per-trial records of a protocol (language sessions flattened to queries, each with its
    session's id as ``"session"``)."""
    records = []
    for path in sorted((Path(out) / "trials" / protocol).rglob("*.json")):
        r = read_json(path, "trial record")
        if r.get("status") != "done":
            continue
        records += [{**q, "session": r["id"]} for q in r["queries"]] if protocol == "language" else [r]
    return records


def write_tables(out: str | Path, protocol: str, skipped: dict[str, str] | None = None) -> str:
    """Writes ``<out>/<protocol>.md`` and ``.csv`` from the records; returns the Markdown."""
    out = Path(out)
    records = load_records(out, protocol)
    if protocol == "fewshot":
        rows = tables.fewshot_rows(records, skipped)
        title = "Few-shot grasping and placing (paper Table 1): successes / trials, ours beside the paper's"
    else:
        rows = tables.language_rows(records)
        title = "Language-guided manipulation (paper Table 2): successes / queries, ours beside the paper's"
    md = tables.to_markdown(rows, title)
    breakdown = tables.failure_breakdown(records)
    if breakdown:
        md += "\n" + tables.to_markdown(breakdown, "Outcomes by reason")
    atomic_write_bytes(out / f"{protocol}.md", md.encode())
    atomic_write_bytes(out / f"{protocol}.csv", tables.to_csv(rows).encode())
    return md
