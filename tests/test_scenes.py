"""Scene generator + world: determinism, settled physics, labels, task poses, loading, bad input."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from pydrake.geometry import Role
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from f3rm_drake import frames
from f3rm_drake.scenes import FIRST_OBJECT_LABEL, SCENE_FAMILIES, generate_scene, scene_digest
from f3rm_drake.systems.drake_models import make_parser
from f3rm_drake.systems.scene_settle import SceneSim
from f3rm_drake.systems.world import add_scene, add_world, load_scene_ground_truth

FAMILIES_UNDER_TEST = ("mug_handle",)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    return {family: generate_scene(family, seed=1, num_distractors=2, out_dir=root / family)
            for family in FAMILIES_UNDER_TEST}


def test_same_arguments_same_files_and_different_seeds_differ(tmp_path, scenes):
    again = generate_scene("mug_handle", seed=1, num_distractors=2, out_dir=tmp_path / "again")
    assert scene_digest(again) == scene_digest(scenes["mug_handle"])
    other = generate_scene("mug_handle", seed=2, num_distractors=2, out_dir=tmp_path / "other")
    assert scene_digest(other) != scene_digest(again)
    poses = [np.array(o["X_WO"]) for o in load_scene_ground_truth(other)["objects"]]
    poses0 = [np.array(o["X_WO"]) for o in load_scene_ground_truth(again)["objects"]]
    assert not np.allclose(poses[0], poses0[0])


@pytest.mark.parametrize("family", FAMILIES_UNDER_TEST)
def test_settled_scene_is_at_rest_apart_and_inside_workspace(scenes, family):
    scene = scenes[family]
    truth = load_scene_ground_truth(scene)
    sim = SceneSim(scene)
    for name, d in sim.min_signed_distances().items():
        assert d > -1e-3, f"{name} penetrates something by {-d * 1000:.2f} mm after settling"
    start = sim.poses()
    for obj in truth["objects"]:  # the directives hold the poses scene.json reports
        np.testing.assert_allclose(start[obj["name"]], obj["X_WO"], atol=1e-5)
    sim.advance(0.3)
    for name, (v, w) in sim.speeds().items():
        assert v < 0.01 and w < 0.2, f"{name} still moving ({v:.3f} m/s, {w:.3f} rad/s)"
    end = sim.poses()
    for name in sim.free:
        assert np.linalg.norm(end[name][:3, 3] - start[name][:3, 3]) < 3e-3, f"{name} moved after settling"
    # Inside the workspace: every collision geometry's bounding points.
    inspector = sim.scene_graph.model_inspector()
    query = sim.scene_graph.get_query_output_port().Eval(sim.scene_graph.GetMyContextFromRoot(sim.context))
    for name, inst in sim.instances.items():
        p = end[name][:3, 3]
        assert 0.3 <= p[0] <= 0.75 and -0.35 <= p[1] <= 0.35, f"{name} at {p} is outside the placement area"
        body = sim.plant.GetBodyByName("body_link", inst)
        for g in sim.plant.GetCollisionGeometriesForBody(body):
            X_WG = query.GetPoseInWorld(g)
            lo, hi = X_WG.translation() - 0.06, X_WG.translation() + 0.06
            assert np.all(lo[:2] > frames.WORKSPACE_MIN[:2] - 0.06) and np.all(hi[:2] < frames.WORKSPACE_MAX[:2] + 0.06)
            assert X_WG.translation()[2] < frames.WORKSPACE_MAX[2], inspector.GetName(g)


@pytest.mark.parametrize("family", FAMILIES_UNDER_TEST)
def test_every_part_has_its_own_label_and_description(scenes, family):
    truth = load_scene_ground_truth(scenes[family])
    labels = [part["label"] for obj in truth["objects"] for part in obj["parts"]]
    assert len(labels) == len(set(labels)) and min(labels) >= FIRST_OBJECT_LABEL
    for obj in truth["objects"]:
        assert obj["description"] and obj["category"] and set(obj["attributes"]) >= {"color", "material", "size"}
        for part in obj["parts"]:
            entry = truth["labels"][str(part["label"])]
            assert entry == {"object": obj["name"], "part": part["name"], "description": part["description"],
                             "category": part["category"]}
            assert obj["attributes"]["color"] in part["description"]
    mug = next(o for o in truth["objects"] if o["category"] == "mug")
    assert [p["name"] for p in mug["parts"]] == ["body", "lip", "handle"]
    assert mug["parts"][2]["description"].startswith("the handle of a ")


def _plant_with_scene(scene_dir):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    parser = make_parser(plant)
    world = add_world(plant, parser)
    instances = add_scene(plant, parser, scene_dir)
    plant.Finalize()
    diagram = builder.Build()
    return world, instances, diagram, scene_graph


def test_directives_load_after_copying_and_parts_carry_their_labels(scenes, tmp_path):
    moved = tmp_path / "copied_scene"
    shutil.copytree(scenes["mug_handle"], moved)
    truth = load_scene_ground_truth(moved)
    world, instances, diagram, scene_graph = _plant_with_scene(moved)
    assert set(instances) == {o["name"] for o in truth["objects"]}
    inspector = scene_graph.model_inspector()
    plant = world.plant
    for obj in truth["objects"]:
        body = plant.GetBodyByName("body_link", instances[obj["name"]])
        found = {}
        for g in plant.GetVisualGeometriesForBody(body):
            props = inspector.GetProperties(g, Role.kPerception)
            found[inspector.GetName(g).split("::")[-1]] = int(props.GetProperty("label", "id"))
        assert found == {p["name"]: p["label"] for p in obj["parts"]}


def _part_distance(sim, truth, obj_name, part_name, p_W) -> float:
    """Signed distance from p_W to the nearest collision piece of one part."""
    query = sim.scene_graph.get_query_output_port().Eval(sim.scene_graph.GetMyContextFromRoot(sim.context))
    inspector = query.inspector()
    body = sim.plant.GetBodyByName("body_link", sim.instances[obj_name])
    ids = {g for g in sim.plant.GetCollisionGeometriesForBody(body)
           if inspector.GetName(g).split("::")[-1].startswith(f"{part_name}_collision")}
    assert ids, f"{obj_name} has no collision pieces for part {part_name}"
    return min(r.distance for r in query.ComputeSignedDistanceToPoint(p_W, threshold=1.0) if r.id_G in ids)


def test_mug_task_poses_sit_on_the_lip_and_the_handle(scenes):
    scene = scenes["mug_handle"]
    truth = load_scene_ground_truth(scene)
    sim = SceneSim(scene)
    mug = next(o for o in truth["objects"] if o["category"] == "mug")
    rim = np.array(mug["frames"]["rim_center"])
    for X in mug["task_poses"]["mug_lip"]:
        X = np.array(X)
        assert frames.is_rigid_transform(X)
        p = X[:3, 3]
        assert abs(_part_distance(sim, truth, mug["name"], "lip", p)) < 0.004  # inside / on the wall
        radial = np.linalg.norm((p - rim[:3, 3])[:2])
        assert abs(radial - (mug["dimensions"]["radius"] - 0.5 * mug["dimensions"]["wall"])) < 0.002
        assert 0.0 < rim[2, 3] - p[2] < 0.01  # fingertips within 1 cm below the rim top
        assert X[:3, 2] @ np.array([0, 0, -1.0]) > 0.99  # approach from above
    for X in mug["task_poses"]["mug_handle"]:
        X = np.array(X)
        assert frames.is_rigid_transform(X)
        assert _part_distance(sim, truth, mug["name"], "handle", X[:3, 3]) < 0.01
        assert _part_distance(sim, truth, mug["name"], "body", X[:3, 3]) > 0.015  # not at the wall
        # Fingers close across the handle: the opening axis is normal to the handle's plane.
        y_mug = np.array(mug["X_WO"])[:3, 1]
        assert abs(X[:3, 1] @ y_mug) > 0.99


def test_bad_arguments_fail_clearly_and_leave_nothing(tmp_path):
    with pytest.raises(ValueError, match="valid families: " + ", ".join(SCENE_FAMILIES)):
        generate_scene("mug_lips", seed=0, out_dir=tmp_path / "a")
    with pytest.raises(ValueError, match="num_distractors must be a non-negative"):
        generate_scene("mug_lip", seed=0, num_distractors=-1, out_dir=tmp_path / "b")
    with pytest.raises(ValueError, match="valid roles"):
        generate_scene("mug_lip", seed=0, role="train", out_dir=tmp_path / "c")
    with pytest.raises(ValueError, match="seed must be"):
        generate_scene("mug_lip", seed=-3, out_dir=tmp_path / "d")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="scene.dmd.yaml"):
        _plant_with_scene(tmp_path)
