"""The simulated cell (m2s_ros.core.sim.world): arms, control, parts, fastening, grasp assist, camera, seeds."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import trimesh

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import invert, make_pose, transform_points
from m2s_ros.core.sim.world import CellWorld


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return CellConfig.load()


@pytest.fixture()
def world(cell, tmp_path):
    w = CellWorld(cell, cache_dir=tmp_path / "cache")
    yield w
    w.close()


@pytest.fixture(scope="module")
def box_mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("meshes") / "box.obj"
    trimesh.creation.box([0.03, 0.03, 0.03]).export(path)
    return path


def _tool_ik(world: CellWorld, arm: str, point: np.ndarray) -> np.ndarray:
    """Joint angles putting the tool point at `point`, gripper pointing down (test helper; planning is not ours)."""
    a = world.arms[arm]
    target = np.asarray(point) + [0, 0, world.cell.tool_offset]
    q = None
    for _ in range(4):
        q = p.calculateInverseKinematics(a.uid, a.links["xarm_gripper_base_link"], target.tolist(), [1, 0, 0, 0],
                                         maxNumIterations=200, residualThreshold=1e-7, physicsClientId=world.client)
        world.set_joints(arm, q[:6])
    return np.array(q[:6])


def test_arms_load_at_config_bases(world, cell):
    assert set(world.arms) == set(cell.arms)
    for name, arm in cell.arms.items():
        s = world.joint_states(name)
        np.testing.assert_allclose(s.positions, arm.home, atol=1e-9)
        assert s.gripper_fraction == pytest.approx(0.0, abs=1e-6)
        uid = world.arms[name].uid
        link_base = p.getLinkState(uid, 0, computeForwardKinematics=True, physicsClientId=world.client)
        np.testing.assert_allclose(link_base[4], arm.base[:3, 3], atol=1e-6)
    # the arms face each other: both tool points lie between the bases
    xl = world.tool_pose("left_arm")[0, 3]
    xr = world.tool_pose("right_arm")[0, 3]
    assert cell.arms["left_arm"].base[0, 3] < xl < xr < cell.arms["right_arm"].base[0, 3]


def test_gripper_linkage_pairs_never_report_self_contact(world):
    for frac in (0.0, 0.5, 1.0):
        world.set_gripper("left_arm", frac, teleport=True)
        p.performCollisionDetection(physicsClientId=world.client)
        uid = world.arms["left_arm"].uid
        links = world.arms["left_arm"].links
        pairs = {tuple(sorted((c[3], c[4]))) for c in p.getContactPoints(uid, uid, physicsClientId=world.client)}
        linkage = {tuple(sorted((links[a], links[b]))) for a, b in
                   [("left_outer_knuckle", "left_inner_knuckle"), ("left_finger", "left_inner_knuckle"),
                    ("right_outer_knuckle", "right_inner_knuckle"), ("right_finger", "right_inner_knuckle")]}
        assert not (pairs & linkage)


def test_joints_reach_position_targets(world):
    q = np.array([0.3, -0.2, -0.8, 0.1, 1.0, 0.2])
    world.set_joint_targets("left_arm", q)
    world.set_gripper("right_arm", True)
    world.step(480)
    np.testing.assert_allclose(world.joint_states("left_arm").positions, q, atol=1e-3)
    assert world.joint_states("right_arm").gripper_fraction > 0.95  # all six gripper joints driven


def test_part_pose_round_trip_and_rest_on_table(world, box_mesh):
    T = make_pose([0.05, -0.1, 0.0155], [0, 0, np.sin(0.3), np.cos(0.3)])
    idx = world.spawn_part("box", box_mesh, T)
    assert idx == 0
    np.testing.assert_allclose(world.part_pose("box"), T, atol=1e-9)
    world.step(240)
    T1 = world.part_pose("box")
    np.testing.assert_allclose(T1[:3, 3], T[:3, 3], atol=3e-3)  # rests on the table top (z = 0)


def test_fasten_holds_a_part_and_unfasten_releases_it(world, box_mesh):
    world.spawn_part("base", box_mesh, make_pose([0.0, 0.0, 0.0155]))
    world.step(60)
    # a part held in the air above the base, as if placed there by an arm
    world.spawn_part("top", box_mesh, make_pose([0.0, 0.0, 0.08]))
    world.fasten("top", "base")
    T_rel = invert(world.part_pose("base")) @ world.part_pose("top")
    world.step(240)
    T_rel_after = invert(world.part_pose("base")) @ world.part_pose("top")
    np.testing.assert_allclose(T_rel_after, T_rel, atol=2e-3)
    with pytest.raises(ValueError):
        world.fasten("top", "base")
    world.unfasten("top")
    world.step(240)
    assert world.part_pose("top")[2, 3] < 0.06  # falls onto the base once free


def test_grasp_assist_holds_part_until_gripper_opens(world, box_mesh, cell):
    world.spawn_part("b", box_mesh, make_pose([-0.25, 0.0, 0.0155]))
    world.step(30)
    _tool_ik(world, "left_arm", [-0.25, 0.0, 0.02])
    world.set_gripper("left_arm", True)
    world.step(240)
    assert world.held_part("left_arm") == "b"
    assert 0.05 < world.joint_states("left_arm").gripper_fraction < 0.95  # fingers stopped on the part
    q_up = _tool_ik(world, "left_arm", [-0.25, 0.0, 0.20])
    world.set_joints("left_arm", world.cell.arms["left_arm"].home)
    world.set_joints("left_arm", q_up)
    world.step(120)
    assert world.part_pose("b")[2, 3] > 0.15  # lifted with the gripper
    world.set_gripper("left_arm", False)
    assert world.held_part("left_arm") is None
    world.step(240)
    assert world.part_pose("b")[2, 3] < 0.05  # dropped


def test_render_shapes_and_depth_in_metres(world, cell):
    rgb, depth, seg, K = world.render_camera(noise=False)
    h, w = cell.camera.height, cell.camera.width
    assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
    assert depth.shape == (h, w) and depth.dtype == np.float32
    assert seg.shape == (h, w) and seg.dtype == np.int32
    np.testing.assert_allclose(K, cell.camera.K)
    assert np.all(seg == -1)  # no parts yet
    # table points seen by the camera: depth equals their z in the optical frame, at the pixel K predicts
    T_cam_world = invert(cell.camera.pose_world())
    for pt in ([0.0, 0.0, 0.0], [0.15, 0.1, 0.0], [-0.2, -0.2, 0.0]):
        pc = transform_points(T_cam_world, np.array([pt]))[0]
        u, v = (K @ (pc / pc[2]))[:2]
        assert depth[int(round(v)), int(round(u))] == pytest.approx(pc[2], abs=4e-3)


def test_render_segments_parts_by_index(world, box_mesh, cell):
    world.spawn_part("a", box_mesh, make_pose([0.1, 0.0, 0.0155]))
    world.spawn_part("b", box_mesh, make_pose([-0.1, 0.05, 0.0155]))
    _, depth, seg, K = world.render_camera(noise=False)
    T_cam_world = invert(cell.camera.pose_world())
    for idx, centre in ((0, [0.1, 0.0, 0.031]), (1, [-0.1, 0.05, 0.031])):
        pc = transform_points(T_cam_world, np.array([centre]))[0]
        u, v = (K @ (pc / pc[2]))[:2]
        assert seg[int(round(v)), int(round(u))] == idx
        assert depth[int(round(v)), int(round(u))] == pytest.approx(pc[2], abs=5e-3)
    assert set(np.unique(seg)) == {-1, 0, 1}


def test_same_seed_same_world(cell, box_mesh, tmp_path):
    def run(seed: int):
        with CellWorld(cell, seed=seed, cache_dir=tmp_path) as w:
            w.spawn_part("b", box_mesh, make_pose([0.0, 0.0, 0.2], [0.1, 0.2, 0.0, 0.97]))
            w.set_joint_targets("left_arm", [0.2, -0.3, -0.5, 0.0, 1.0, 0.0])
            w.step(200)
            _, depth, _, _ = w.render_camera(noise=True)
            return w.part_pose("b"), w.joint_states("left_arm").positions, depth

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert not np.array_equal(a[2], c[2])  # the seed drives the depth noise


def test_reset_restores_the_initial_world(world, box_mesh, cell):
    world.spawn_part("b", box_mesh, make_pose([0.0, 0.0, 0.0155]))
    world.set_joints("left_arm", [0.5, 0, 0, 0, 0, 0])
    world.reset(seed=11)
    assert world.parts == {} and world.seed == 11 and world.sim_time == 0.0
    np.testing.assert_allclose(world.joint_states("left_arm").positions, cell.arms["left_arm"].home)
    assert world.spawn_part("b", box_mesh, make_pose([0.0, 0.0, 0.0155])) == 0


def test_concave_mesh_is_decomposed_and_cached(world, tmp_path):
    # an L-shaped (concave) part: its collision must not be one convex hull
    a = trimesh.creation.box([0.12, 0.03, 0.03])
    b = trimesh.creation.box([0.03, 0.03, 0.12])
    b.apply_translation([0.045, 0.0, 0.045])
    mesh_path = tmp_path / "L.obj"
    trimesh.util.concatenate([a, b]).export(mesh_path)
    world.spawn_part("L", mesh_path, make_pose([0.0, 0.0, 0.016]))
    cached = list((tmp_path / "cache").glob("*_vhacd.obj"))
    assert len(cached) == 1
    # a probe in the notch of the L (inside the hull, outside the part) is free
    probe = trimesh.creation.icosphere(radius=0.01)
    probe_path = tmp_path / "probe.obj"
    probe.export(probe_path)
    world.spawn_part("probe", probe_path, make_pose([-0.01, 0.0, 0.016 + 0.04]), static=True)
    p.performCollisionDetection(physicsClientId=world.client)
    assert not p.getContactPoints(world.parts["L"].uid, world.parts["probe"].uid, physicsClientId=world.client)


def test_scene_state_mirror_renders_the_same(world, box_mesh, cell):
    world.spawn_part("b", box_mesh, make_pose([0.1, 0.0, 0.0155]))
    world.set_joints("left_arm", [0.3, -0.2, -0.8, 0.1, 1.0, 0.2])
    rgb, depth, seg, _ = world.render_camera(noise=False)
    with CellWorld(cell, grasp_assist=False) as mirror:
        mirror.apply_scene_state(world.scene_state())
        rgb2, depth2, seg2, _ = mirror.render_camera(noise=False)
    assert np.mean(np.abs(depth2 - depth) > 1e-3) < 1e-3
    np.testing.assert_array_equal(seg2, seg)


def test_fastened_subassembly_has_no_inner_contacts(world, box_mesh):
    world.spawn_part("a", box_mesh, make_pose([0.0, 0.0, 0.0155]))
    world.spawn_part("b", box_mesh, make_pose([0.025, 0.0, 0.0155]))  # overlaps a by 5 mm, as joined parts may
    world.spawn_part("c", box_mesh, make_pose([0.0, 0.0, 0.04]))  # overlaps a and b from above
    world.fasten("b", "a")
    world.fasten("c", "b")
    with pytest.raises(ValueError, match="already joined"):
        world.fasten("a", "c")
    assert world.fastened_group("a") == {"a", "b", "c"}
    p.performCollisionDetection(physicsClientId=world.client)
    uids = {k: world.parts[k].uid for k in "abc"}
    for x, y in (("a", "b"), ("a", "c"), ("b", "c")):
        assert not p.getContactPoints(uids[x], uids[y], physicsClientId=world.client)
    world.step(120)  # joined and overlapping, yet nothing flies apart
    assert np.linalg.norm(world.part_pose("c")[:3, 3] - [0.0, 0.0, 0.04]) < 5e-3
    world.unfasten("c")
    p.performCollisionDetection(physicsClientId=world.client)
    assert p.getContactPoints(uids["a"], uids["c"], physicsClientId=world.client)  # collide again once apart


def test_a_part_may_be_fastened_to_several(world, box_mesh):
    world.spawn_part("a", box_mesh, make_pose([-0.03, 0.0, 0.0155]))
    world.spawn_part("b", box_mesh, make_pose([0.03, 0.0, 0.0155]))
    world.spawn_part("bridge", box_mesh, make_pose([0.0, 0.0, 0.0455]))
    world.fasten("bridge", "a")
    world.fasten("bridge", "b")
    assert world.parts["bridge"].fastened_to == "a" and set(world.parts["bridge"].joints) == {"a", "b"}
    world.unfasten("bridge", "a")
    assert set(world.parts["bridge"].joints) == {"b"}
    with pytest.raises(ValueError, match="not fastened to"):
        world.unfasten("bridge", "a")
    world.fasten("a", "world")
    world.remove_part("b")  # removing a part drops the fastenings to it
    assert world.parts["bridge"].joints == {} and world.parts["a"].fastened_to == "world"


def test_fasten_to_world_holds_in_the_air(world, box_mesh):
    T = make_pose([0.1, 0.1, 0.3], [0.0, 0.0, np.sin(0.4), np.cos(0.4)])
    world.spawn_part("f", box_mesh, T)
    world.fasten("f", "world")
    world.step(240)
    np.testing.assert_allclose(world.part_pose("f"), T, atol=2e-3)
    world.unfasten("f", "table")
    world.step(240)
    assert world.part_pose("f")[2, 3] < 0.05


def test_arm_contacts_say_what_a_stalled_arm_presses_on(world, cell, box_mesh):
    """The world's account of a stall: an arm driven into the table reports the table, with the link and a force;
    an arm in free space reports nothing."""
    home = cell.arms["left_arm"].home
    world.step(60)
    assert world.arm_contacts("left_arm") == []
    into = home + np.array([0.1, 1.1, 0.0, 0.0, 0.0, 0.0])  # the tool 4 cm below the table top
    world.set_joint_targets("left_arm", into)
    world.step(480)
    touched = world.arm_contacts("left_arm")
    assert touched and touched[0]["touches"] == "table" and touched[0]["force_n"] > 1.0, touched
    assert touched[0]["link"].startswith("left_arm/")
    assert world.arm_contacts("right_arm") == []
