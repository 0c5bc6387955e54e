"""The whole pipeline, stage by stage: scene -> scan -> teacher features ->
feature field -> task from demos -> grasp inference -> execution; and the
same as one Drake Diagram (``build_pipeline_diagram``: Scanner ->
TeacherSystem -> FeatureFieldLearner -> GraspSelector -> GraspExecutor,
whose Panda station holds the plant, SceneGraph, controllers and Meshcat).

Each stage reuses what is already on disk (a scan directory, its feature
cache, a field scene directory), so an evaluation sweep scans and learns
each scene once and a rerun continues where it stopped. ``StageTimes``
collects the wall time of every stage (scan, teacher, field, inference,
planning, execution).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource

from f3rm_drake.systems.config import ExecutionConfig
from f3rm_drake.systems.execution import TrialOutcome, execute_grasp

#: Stages timed by ``StageTimes`` (and reported by the trial benchmark).
STAGES = ("scan", "teacher", "field", "inference", "planning", "execution")


#: Proposal rotations per voxel, not the paper's 8: only the best 256 proposals are optimised
#: on a CPU, and with 8 sim-oracle mug-handle grasps went to the lip though the handle pose cost less.
ROTATIONS_PER_VOXEL = 32
#: The ``InferenceConfig`` overrides both kinds of inference share.
POSE_SEARCH = {"max_poses": 256, "min_poses": 64, "rotations_per_voxel": ROTATIONS_PER_VOXEL}
#: Language proposals only near the best query similarity, not the paper's every language voxel:
#: 21/50 against 18-19/50 on the oracle language protocol, fewer wrong-object grasps (docs/evaluation.md).
LANGUAGE_FOCUS = 0.1
#: "A next to B" searched as the A nearest to B (not in the paper): 22/50, wrong-object grasps 3 against 7.
LANGUAGE_RELATIONS = True
#: The demos whose best pose fits the named object best, not the paper's nearest by text: on the scans of
#: 2026-12-17 both mug tasks' features read as the demo mug, text sent 2 of 50 queries to the lip demos,
#: and fit gave 18/50 against 13/50 (docs/evaluation.md).
LANGUAGE_RETRIEVAL = "fit"
#: The pipeline's additions to the paper's language inference (``InferenceConfig.language``).
LANGUAGE_EXTRAS = {"language_focus": LANGUAGE_FOCUS, "relations": LANGUAGE_RELATIONS, "retrieval": LANGUAGE_RETRIEVAL}


@dataclasses.dataclass
class PipelineConfig:
    """Sizes of every stage (defaults: the demo's and the evaluation's, sized for a 2-core CPU)."""

    teacher: str = "sim-oracle"
    field: str = "fusion"
    views: int = 30
    width: int = 640
    height: int = 360
    #: Distillation steps (None: the field's default, fusion 1000). 30 steps left the
    #: sim-oracle features nearly constant (cos to "a green glass mug" 0.38 on the mug
    #: and on the plates alike), so no voxel passed the language filter.
    field_steps: int | None = None
    #: Overrides of ``fields.fusion.FusionConfig`` (fusion field only).
    fusion: dict = dataclasses.field(default_factory=lambda: {"color_rays_per_view": 1024})
    device: str = "cpu"
    #: Overrides of ``grasping.InferenceConfig`` (demo-driven / language).
    inference: dict = dataclasses.field(default_factory=lambda: dict(POSE_SEARCH))
    language: dict = dataclasses.field(
        default_factory=lambda: {**POSE_SEARCH, "steps": 60, **LANGUAGE_EXTRAS})
    execution: ExecutionConfig = dataclasses.field(default_factory=ExecutionConfig)
    progress: bool = False

    def field_config(self):
        """The ``FusionConfig`` / ``NerfConfig`` its fields train with (``field_steps`` applied)."""
        from f3rm_drake.fields.training import effective_config

        return effective_config(self.field, self.fusion_config(), self.field_steps, self.device)

    def hash_backend(self) -> str:
        """The hash grid backend its fields train with on ``device``: tiny-cuda-nn on a GPU that has it."""
        from f3rm_drake.fields.encodings import resolve_hash_backend

        return resolve_hash_backend(self.field_config().hash_backend, self.device)

    def fusion_config(self):
        """The ``FusionConfig`` of ``fusion`` (None for a nerf field: its defaults)."""
        if self.field != "fusion":
            return None
        from f3rm_drake.fields.fusion import FusionConfig

        return FusionConfig(**self.fusion)


class StageTimes(dict):
    """Wall seconds per stage (sums over calls)."""

    def add(self, stage: str, seconds: float) -> None:
        self[stage] = self.get(stage, 0.0) + float(seconds)

    def timer(self, stage: str):
        times = self

        class _Timer:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                times.add(stage, time.perf_counter() - self.t0)
        return _Timer()


def scan_scene(scene_dir: str | Path, out: str | Path, config: PipelineConfig, times: StageTimes) -> Path:
    """Scans ``scene_dir`` into ``out`` unless a scan is already there."""
    from f3rm_drake.systems.scan import run_scan

    out = Path(out)
    if not (out / "transforms.json").is_file():
        with times.timer("scan"):
            run_scan(scene_dir, out, views=config.views, width=config.width, height=config.height,
                     overwrite=out.exists(), progress=config.progress)
    return out


def learn_field(scan_dir: str | Path, config: PipelineConfig, times: StageTimes):
    """The teacher's feature cache and the field for a scan (trained once, then loaded; retrained
    when the saved field's ``metrics.json`` records other settings)."""
    from f3rm_drake.fields import load_field, train_field
    from f3rm_drake.fields.training import trained_with
    from f3rm_drake.teachers import extract_features, get_spec

    scan_dir = Path(scan_dir)
    field_dir = scan_dir / "fields" / f"{config.teacher}_{config.field}"
    if (field_dir / "config.json").is_file() and trained_with(field_dir, config.field_config(), config.device):
        return load_field(field_dir, device=config.device)
    if get_spec(config.teacher).kind != "field":
        with times.timer("teacher"):
            extract_features(scan_dir, config.teacher, progress=config.progress, device=config.device)
    with times.timer("field"):
        return train_field(scan_dir, config.teacher, field=config.field, steps=config.field_steps,
                           device=config.device, out=field_dir, config=config.fusion_config(),
                           progress=config.progress, evaluate=False)


def demo_task(task: str, demo_scans: Sequence[Path], config: PipelineConfig, times: StageTimes):
    """The task embedding from the ground-truth demos of ``demo_scans`` (one per scan)."""
    from f3rm_drake.grasping import make_demos_from_ground_truth, make_task

    demos, fields = [], {}
    for scan in demo_scans:
        fields[str(scan)] = learn_field(scan, config, times)
        demos += make_demos_from_ground_truth(scan, task)[:1]
    with times.timer("inference"):
        return make_task(task, demos, fields)


def infer_demo_grasps(field, task, config: PipelineConfig, times: StageTimes):
    """Ranked poses matching the task's demos (``grasping.infer_poses``)."""
    from f3rm_drake.grasping import InferenceConfig, infer_poses

    with times.timer("inference"):
        return infer_poses(field, task, InferenceConfig(device=config.device, **config.inference))


def infer_text_grasps(field, tasks, query: str, config: PipelineConfig, times: StageTimes,
                      text_encoder=None):
    """Ranked poses for a text query (``grasping.infer_language``)."""
    from f3rm_drake.grasping import InferenceConfig, infer_language
    from f3rm_drake.teachers import get_text_encoder

    with times.timer("inference"):
        encoder = text_encoder or get_text_encoder(config.teacher, device=config.device)
        return infer_language(field, tasks, query, encoder,
                              InferenceConfig.language(device=config.device, **config.language))


def execute(scan_dir: Path, result, task: str, config: PipelineConfig, times: StageTimes,
            target: str | None = None, meshcat=None) -> TrialOutcome:
    """Executes a ``GraspResult`` in the scan's scene; planning / execution times go to ``times``."""
    grasps = [np.asarray(g["X_WG"]) for g in result.grasps]
    outcome = execute_grasp(scan_dir, grasps, task, target=target, config=config.execution, meshcat=meshcat)
    if not grasps and result.reason:
        outcome.skipped.append({"index": None, "reason": result.reason})
    times.add("planning", outcome.timings.get("planning", 0.0))
    times.add("execution", outcome.timings.get("execution", 0.0) + outcome.timings.get("place", 0.0))
    return outcome


# -- the pipeline as one Diagram ------------------------------------------------------
class Scanner(LeafSystem):
    """Output ``scan`` (abstract path): the selfie-stick scan of ``scene_dir`` into ``out``
    (``systems.scan.run_scan``, made on first evaluation, reused when on disk)."""

    def __init__(self, scene_dir: str | Path, out: str | Path, config: PipelineConfig, times: StageTimes):
        super().__init__()
        self._args = (Path(scene_dir), Path(out), config, times)
        self.DeclareAbstractOutputPort("scan", lambda: AbstractValue.Make(object()), self._calc,
                                       prerequisites_of_calc={self.nothing_ticket()})

    def _calc(self, context, output) -> None:
        output.set_value(scan_scene(*self._args))


class AfterFeatures(LeafSystem):
    """Passes ``scan`` on once ``features`` are computed, so the field learner reads the cache."""

    def __init__(self) -> None:
        super().__init__()
        scan = self.DeclareAbstractInputPort("scan", AbstractValue.Make(object()))
        features = self.DeclareAbstractInputPort("features", AbstractValue.Make(object()))
        self.DeclareAbstractOutputPort("scan", lambda: AbstractValue.Make(object()), self._calc,
                                       prerequisites_of_calc={scan.ticket(), features.ticket()})

    def _calc(self, context, output) -> None:
        self.get_input_port(1).Eval(context)
        output.set_value(self.get_input_port(0).Eval(context))


class GraspExecutor(LeafSystem):
    """Inputs ``scan`` and ``grasps`` (GraspResult); output ``outcome`` (TrialOutcome):
    plans and simulates the trial on the Panda station (its own plant + SceneGraph,
    controllers and Meshcat visualiser, built in the scene's current state).
    ``task`` None: the grasps' task, or for a text query ``evaluation.protocols.judged_task``
    (the named object held, unless the query names a part)."""

    def __init__(self, task: str | None, config: PipelineConfig, times: StageTimes, target: str | None = None,
                 meshcat=None) -> None:
        super().__init__()
        self._task, self._config, self._times, self._target, self._meshcat = task, config, times, target, meshcat
        scan = self.DeclareAbstractInputPort("scan", AbstractValue.Make(object()))
        grasps = self.DeclareAbstractInputPort("grasps", AbstractValue.Make(object()))
        self.DeclareAbstractOutputPort("outcome", lambda: AbstractValue.Make(object()), self._calc,
                                       prerequisites_of_calc={scan.ticket(), grasps.ticket()})

    def _calc(self, context, output) -> None:
        from f3rm_drake.evaluation.protocols import judged_task

        result = self.get_input_port(1).Eval(context)
        task = self._task or (judged_task(result.query, result.task) if result.mode == "language" else result.task)
        output.set_value(execute(self.get_input_port(0).Eval(context), result, task, self._config, self._times,
                                 target=self._target, meshcat=self._meshcat))


def build_pipeline_diagram(scene_dir: str | Path, scan_out: str | Path, tasks: list, config: PipelineConfig,
                           times: StageTimes, requests: list[dict]) -> Diagram:
    """Scanner -> TeacherSystem -> FeatureFieldLearner -> one GraspSelector and
    GraspExecutor per request.

    A request is ``{"query": str ("" = the first task's demos), "task": str or
    None (the retrieved one), "target": object name or None, "meshcat": Meshcat
    or None}``; ``tasks`` (built from demos) feed every selector. Evaluating the
    exported ``outcome_<i>`` port runs the stages it needs once (Drake caches
    the scan, features, field and grasps); ``field`` and ``grasps_<i>`` are
    exported too.
    """
    from f3rm_drake.grasping import InferenceConfig
    from f3rm_drake.systems.field_learner import FeatureFieldLearner
    from f3rm_drake.systems.grasp_selector import GraspSelector
    from f3rm_drake.systems.teacher_system import TeacherSystem
    from f3rm_drake.teachers import get_spec, get_text_encoder

    builder = DiagramBuilder()
    scanner = builder.AddNamedSystem("scanner", Scanner(scene_dir, scan_out, config, times))
    scan_port = scanner.get_output_port(0)
    if get_spec(config.teacher).kind != "field":
        teacher = builder.AddNamedSystem("teacher", TeacherSystem(config.teacher, device=config.device))
        gate = builder.AddNamedSystem("after_features", AfterFeatures())
        builder.Connect(scan_port, teacher.get_input_port(0))
        builder.Connect(scan_port, gate.get_input_port(0))
        builder.Connect(teacher.get_output_port(0), gate.get_input_port(1))
        scan_port = gate.get_output_port(0)
    learner = builder.AddNamedSystem("field_learner", FeatureFieldLearner(
        config.teacher, config.field, device=config.device, steps=config.field_steps, config=config.fusion_config(),
        evaluate=False))
    builder.Connect(scan_port, learner.get_input_port(0))
    builder.ExportOutput(scanner.get_output_port(0), "scan")
    builder.ExportOutput(learner.get_output_port(0), "field")
    tasks_source = builder.AddNamedSystem("tasks", ConstantValueSource(AbstractValue.Make(list(tasks))))
    encoder = None
    for i, request in enumerate(requests):
        query = request.get("query") or ""
        if query:
            encoder = encoder or get_text_encoder(config.teacher, device=config.device)
            selector = GraspSelector(InferenceConfig.language(device=config.device, **config.language), encoder)
        else:
            selector = GraspSelector(InferenceConfig(device=config.device, **config.inference))
        selector = builder.AddNamedSystem(f"grasp_selector_{i}", selector)
        query_source = builder.AddNamedSystem(f"query_{i}", ConstantValueSource(AbstractValue.Make(query)))
        builder.Connect(learner.get_output_port(0), selector.GetInputPort("field"))
        builder.Connect(tasks_source.get_output_port(0), selector.GetInputPort("tasks"))
        builder.Connect(query_source.get_output_port(0), selector.GetInputPort("query"))
        executor = builder.AddNamedSystem(f"grasp_executor_{i}", GraspExecutor(
            request.get("task"), config, times, request.get("target"), request.get("meshcat")))
        builder.Connect(scan_port, executor.get_input_port(0))
        builder.Connect(selector.GetOutputPort("grasps"), executor.get_input_port(1))
        builder.ExportOutput(selector.GetOutputPort("grasps"), f"grasps_{i}")
        builder.ExportOutput(executor.get_output_port(0), f"outcome_{i}")
    diagram = builder.Build()
    diagram.set_name("f3rm_pipeline")
    return diagram
