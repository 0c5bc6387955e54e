"""Scene generator + world: determinism, settled physics, labels, task poses, loading, bad input."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from pydrake.geometry import Role
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from f3rm_drake import frames
from f3rm_drake.scenes import FIRST_OBJECT_LABEL, SCENE_FAMILIES, scene_digest
from f3rm_drake.systems.drake_models import make_parser
from f3rm_drake.systems.scene_settle import SceneSim, generate_settled_scene
from f3rm_drake.systems.world import add_scene, add_world, load_scene_ground_truth

FAMILIES_UNDER_TEST = SCENE_FAMILIES


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    return {family: generate_settled_scene(family, seed=1, num_distractors=2 if family == "mug_handle" else 1,
                                           out_dir=root / family)
            for family in FAMILIES_UNDER_TEST}


@pytest.fixture(scope="module")
def sims(scenes):
    cache = {}

    def get(family):
        if family not in cache:
            cache[family] = SceneSim(scenes[family])
        return cache[family]
    return get


def test_same_arguments_same_files_and_different_seeds_differ(tmp_path, scenes):
    again = generate_settled_scene("mug_handle", seed=1, num_distractors=2, out_dir=tmp_path / "again")
    assert scene_digest(again) == scene_digest(scenes["mug_handle"])
    other = generate_settled_scene("mug_handle", seed=2, num_distractors=2, out_dir=tmp_path / "other")
    assert scene_digest(other) != scene_digest(again)
    poses = [np.array(o["X_WO"]) for o in load_scene_ground_truth(other)["objects"]]
    poses0 = [np.array(o["X_WO"]) for o in load_scene_ground_truth(again)["objects"]]
    assert not np.allclose(poses[0], poses0[0])


@pytest.mark.parametrize("family", FAMILIES_UNDER_TEST)
def test_settled_scene_is_at_rest_apart_and_inside_workspace(scenes, family):
    scene = scenes[family]
    truth = load_scene_ground_truth(scene)
    sim = SceneSim(scene)  # its own: this test moves time forward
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
    # Inside the workspace: every collision piece's origin; each object's centre in the placement area.
    query = sim.scene_graph.get_query_output_port().Eval(sim.scene_graph.GetMyContextFromRoot(sim.context))
    for name, inst in sim.instances.items():
        body = sim.plant.GetBodyByName("body_link", inst)
        points = np.array([query.GetPoseInWorld(g).translation()
                           for g in sim.plant.GetCollisionGeometriesForBody(body)])
        assert np.all(points[:, :2] > frames.WORKSPACE_MIN[:2]) and np.all(points < frames.WORKSPACE_MAX), name
        centre = 0.5 * (points.min(0) + points.max(0))
        assert 0.3 <= centre[0] <= 0.75 and -0.35 <= centre[1] <= 0.35, f"{name} at {centre} is outside"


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
    expected_parts = {"mug": ["body", "lip", "handle"], "caterpillar": ["body", "head", "eyes", "ear_left", "ear_right"],
                      "screwdriver": ["handle", "shaft"], "cup": ["body", "rim"]}
    for obj in truth["objects"]:
        if obj["category"] in expected_parts:
            assert [p["name"] for p in obj["parts"]] == expected_parts[obj["category"]]
        if obj["category"] == "drying rack":
            pegs = [p for p in obj["parts"] if p["name"].startswith("peg_")]
            assert len(pegs) >= 2 and all(p["category"] == "rack peg" for p in pegs)
            assert {f"{p['name']}_tip" for p in pegs} == set(obj["frames"])
    targets = [o for o in truth["objects"] if o["role"] == "target"]
    family_category = {"mug_lip": "mug", "mug_handle": "mug", "caterpillar_ear": "caterpillar",
                       "screwdriver_handle": "screwdriver", "cup_on_rack": "drying rack", "language": "mug"}
    assert family_category[family] in {o["category"] for o in targets}
    task = {"language": "mug_lip", "cup_on_rack": "cup_grasp"}.get(family, family)
    assert any(o["task_poses"].get(task) for o in targets), f"no {task} task poses in a {family} scene"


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


def test_mug_task_poses_sit_on_the_lip_and_the_handle(scenes, sims):
    truth = load_scene_ground_truth(scenes["mug_handle"])
    sim = sims("mug_handle")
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


def _target(truth, category):
    return next(o for o in truth["objects"] if o["category"] == category and o["role"] == "target")


def test_caterpillar_ear_poses_pinch_each_ear_from_above(scenes, sims):
    truth = load_scene_ground_truth(scenes["caterpillar_ear"])
    sim = sims("caterpillar_ear")
    cat = _target(truth, "caterpillar")
    poses = [np.array(X) for X in cat["task_poses"]["caterpillar_ear"]]
    assert len(poses) == 2
    forward = np.array(cat["X_WO"])[:3, 0]
    for X, ear in zip(poses, ("ear_left", "ear_right")):
        assert _part_distance(sim, truth, cat["name"], ear, X[:3, 3]) < 0.0  # inside the ear
        other = "ear_right" if ear == "ear_left" else "ear_left"
        assert _part_distance(sim, truth, cat["name"], other, X[:3, 3]) > 0.005
        assert X[2, 2] < -0.99 and abs(X[:3, 1] @ forward) > 0.99  # from above, across the thin ear


def test_screwdriver_poses_hold_the_handle_not_the_shaft(scenes, sims, tmp_path):
    truth = load_scene_ground_truth(scenes["screwdriver_handle"])
    sim = sims("screwdriver_handle")
    sd = _target(truth, "screwdriver")
    axis = np.array(sd["X_WO"])[:3, 2]
    for X in map(np.array, sd["task_poses"]["screwdriver_handle"]):
        assert frames.is_rigid_transform(X)
        assert _part_distance(sim, truth, sd["name"], "handle", X[:3, 3]) < 0.0
        assert _part_distance(sim, truth, sd["name"], "shaft", X[:3, 3]) > 0.01
        assert abs(X[:3, 1] @ axis) < 1e-6 and X[2, 2] < -0.99  # fingers close across the handle, from above
    # The other pose (lying vs standing in a holder) also appears across seeds.
    truths = [load_scene_ground_truth(generate_settled_scene("screwdriver_handle", seed=s, num_distractors=0,
                                                             out_dir=tmp_path / str(s))) for s in range(4)]
    poses = {t["objects"][-1]["attributes"]["pose"] for t in truths} | {sd["attributes"]["pose"]}
    assert poses == {"lying", "standing"}


def _set_pose(sim, name, X):
    from pydrake.math import RigidTransform
    body = sim.plant.GetBodyByName("body_link", sim.instances[name])
    sim.plant.SetFreeBodyPose(sim.plant_context, body, RigidTransform(X))


def _distance_between(sim, name_a, name_b) -> float:
    query = sim.scene_graph.get_query_output_port().Eval(sim.scene_graph.GetMyContextFromRoot(sim.context))
    ids = {}
    for name in (name_a, name_b):
        body = sim.plant.GetBodyByName("body_link", sim.instances[name])
        ids[name] = set(sim.plant.GetCollisionGeometriesForBody(body))
    return min(query.ComputeSignedDistancePairClosestPoints(a, b).distance for a in ids[name_a] for b in ids[name_b])


def test_cup_grasp_pinches_the_wall_and_place_poses_hang_the_cup_on_a_peg(scenes, sims):
    truth = load_scene_ground_truth(scenes["cup_on_rack"])
    sim = SceneSim(scenes["cup_on_rack"])  # its own: the cup is moved
    cup, rack = _target(truth, "cup"), _target(truth, "drying rack")
    X_WC = np.array(cup["X_WO"])
    X_grasp = np.array(cup["task_poses"]["cup_grasp"][0])
    dims = cup["dimensions"]
    radius = dims["bottom_radius"] + (dims["radius"] - dims["bottom_radius"]) * dims["grasp_height"] / dims["height"]
    half_chord = np.sqrt(radius ** 2 - dims["grasp_offset"] ** 2)
    assert abs(X_grasp[2, 2]) < 1e-6  # approach horizontal
    axis_to_G = X_grasp[:3, 3] - (X_WC[:3, 3] + X_WC[:3, 2] * dims["grasp_height"])
    assert abs(axis_to_G @ X_grasp[:3, 2] + dims["grasp_offset"]) < 1e-6  # short of the axis
    for sign in (1, -1):  # both fingertips on the wall
        tip = X_grasp[:3, 3] + sign * X_grasp[:3, 1] * half_chord
        assert abs(_part_distance(sim, truth, cup["name"], "body", tip)) < 0.002
    assert rack["holds"] == cup["name"] and len(rack["task_poses"]["cup_on_rack"]) >= 8
    for X_place in map(np.array, rack["task_poses"]["cup_on_rack"][::4]):
        X_WC_place = X_place @ np.linalg.inv(X_grasp) @ X_WC  # the held cup moves with the gripper
        _set_pose(sim, cup["name"], X_WC_place)
        assert _distance_between(sim, cup["name"], rack["name"]) > 0.0, "the hung cup penetrates the rack"
        assert X_WC_place[2, 2] < -0.99  # upside down
        tips = [np.array(f)[:3, 3] for f in rack["frames"].values()]
        inner_bottom = X_WC_place[:3, 3] + X_WC_place[:3, 2] * cup["dimensions"]["bottom"]
        assert min(np.linalg.norm(inner_bottom - t) for t in tips) < 0.005  # resting on a peg tip
    _set_pose(sim, cup["name"], X_WC)


def test_language_scenes_mix_mugs_and_out_of_distribution_objects(scenes):
    truth = load_scene_ground_truth(scenes["language"])
    mugs = [o for o in truth["objects"] if o["category"] == "mug"]
    assert len(mugs) >= 2 and len({m["description"] for m in mugs}) == len(mugs)
    assert {o["category"] for o in truth["objects"]} & {"tape", "marker", "spoon", "bowl"}


def test_demo_role_uses_the_two_demo_instances_and_test_role_varies():
    from f3rm_drake.scenes import build_objects
    demo = [build_objects("mug_handle", s, 0, "demo")[0][0].description for s in (0, 1, 2)]
    assert demo == ["a red ceramic mug", "a white ceramic mug", "a red ceramic mug"]
    tests = {build_objects("mug_handle", s, 0, "test")[0][0].dims["radius"] for s in range(5)}
    assert len(tests) == 5


def test_bad_arguments_fail_clearly_and_leave_nothing(tmp_path):
    with pytest.raises(ValueError, match="valid families: " + ", ".join(SCENE_FAMILIES)):
        generate_settled_scene("mug_lips", seed=0, out_dir=tmp_path / "a")
    with pytest.raises(ValueError, match="num_distractors must be a non-negative"):
        generate_settled_scene("mug_lip", seed=0, num_distractors=-1, out_dir=tmp_path / "b")
    with pytest.raises(ValueError, match="valid roles"):
        generate_settled_scene("mug_lip", seed=0, role="train", out_dir=tmp_path / "c")
    with pytest.raises(ValueError, match="seed must be"):
        generate_settled_scene("mug_lip", seed=-3, out_dir=tmp_path / "d")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="scene.dmd.yaml"):
        _plant_with_scene(tmp_path)


@pytest.mark.slow
def test_layout_leaves_out_distractors_that_do_not_fit_but_never_a_target():
    from f3rm_drake.scenes.distractors import make_box
    from f3rm_drake.scenes.generate import layout

    rng = np.random.default_rng(0)
    boxes = [make_box(rng) for _ in range(60)]  # far more than the placement region holds
    poses = layout(boxes, np.random.default_rng(1), ["target"] + ["distractor"] * 59, tries=50)
    assert poses[0] is not None
    assert 1 <= sum(X is not None for X in poses[1:]) < 59
    with pytest.raises(RuntimeError, match="could not place"):
        layout(boxes, np.random.default_rng(1), ["target"] * 60, tries=50)
