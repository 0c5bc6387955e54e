"""The pipeline's typed config tree: presets, YAML files and dotted overrides."""

from __future__ import annotations

import dataclasses

import pytest

from f3rm_drake.config import PipelineConfig, load_config, save_config, with_overrides
from f3rm_drake.fields.nerf import default_config
from f3rm_drake.grasping import InferenceConfig, preset


def test_the_pipeline_defaults_are_the_evaluations_inference_settings():
    config = PipelineConfig()
    search = dict(max_poses=256, min_poses=64, rotations_per_voxel=32, ranking="geometric")
    assert config.fewshot == InferenceConfig(**search)
    assert config.language == preset("paper-language", **search, steps=60, language_focus=0.1, relations=True,
                                     retrieval="fit", screen_points=25, search_threads=2)
    assert preset("paper-language") == InferenceConfig(steps=200, lr=2e-3, max_poses=128, min_poses=32,
                                                       collision_before_optimisation=True,
                                                       collision_include_fingers=False)
    assert config.fusion.color_rays_per_view == 1024 and config.fusion.steps == 1000
    assert config.inference("language") == dataclasses.replace(config.language, device="cpu")
    with pytest.raises(ValueError, match="inference mode"):
        config.inference("text")


def test_a_config_file_round_trips_and_a_partial_one_keeps_the_defaults(tmp_path):
    config = with_overrides(PipelineConfig(), ["fewshot.hand_floor=null", "execution.planning.pregrasp_fallbacks=[0.05]",
                                               "views=12"])
    save_config(config, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == config.resolved()
    assert load_config(tmp_path / "config.yaml").fewshot.workspace == PipelineConfig().fewshot.workspace  # tuples
    (tmp_path / "partial.yaml").write_text("teacher: density\nlanguage:\n  steps: 9\n")
    partial = load_config(tmp_path / "partial.yaml")
    assert partial.teacher == "density" and partial.language.steps == 9
    assert partial.language.relations is True and partial.fewshot == PipelineConfig().fewshot
    (tmp_path / "bad.yaml").write_text("language:\n  stepz: 9\n")
    with pytest.raises(ValueError, match="bad.yaml: language.stepz: no such setting"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "other.yaml").write_text("format: something-else\nversion: 1\n")
    with pytest.raises(ValueError, match="format 'something-else'"):
        load_config(tmp_path / "other.yaml")


def test_overrides_are_checked_against_the_settings_types():
    config = with_overrides(PipelineConfig(), ["language.steps=7", "fewshot.hand_floor=0.01", "progress=true",
                                               "fewshot.workspace=[[0, 0, 0], [1, 1, 1]]", "field=nerf"])
    assert config.language.steps == 7 and config.fewshot.hand_floor == 0.01 and config.progress is True
    assert config.fewshot.workspace == ((0, 0, 0), (1, 1, 1)) and config.field == "nerf"
    assert isinstance(with_overrides(config, ["fewshot.lr=1"]).fewshot.lr, float)
    for bad, why in (("language.steps=2.5", "language.steps: expected an integer"),
                     ("progress=1", "progress: expected true or false"),
                     ("fewshot.steps=null", "fewshot.steps: expected an integer"),
                     ("teacher=3", "teacher: expected a string"),
                     ("field=voxels", "field must be one of"),
                     ("language=3", "language: expected a mapping"),
                     ("views.x=3", "views is not a group"),
                     ("language.device=cuda", "the pipeline's device setting applies to inference too"),
                     ("fusion.stepz=3", "no setting 'fusion.stepz'; fusion has voxel_size"),
                     ("steps", "expected KEY=VALUE")):
        with pytest.raises(ValueError, match=why):
            with_overrides(PipelineConfig(), [bad])


def test_nerf_settings_start_from_the_devices_default_nerf():
    config = with_overrides(PipelineConfig(field="nerf"), ["nerf.steps=5"])
    assert config.nerf == dataclasses.replace(default_config("cpu"), steps=5)
    assert PipelineConfig(field="nerf").field_config() == default_config("cpu")
