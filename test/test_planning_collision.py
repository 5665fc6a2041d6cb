"""The coal checker: agreement with pybullet, the held part, allowed contacts, point clouds, the other arm."""
import numpy as np
import pytest

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import make_pose
from m2s_ros.core.planning.collision import (
    Body, CoalChecker, CollisionScene, HeldPart, OtherArm, PybulletChecker, table_body,
)
from m2s_ros.core.planning.kinematics import ArmKinematics


def box(ext, off=(0, 0, 0)):
    e = np.asarray(ext) / 2
    return np.array([[sx * e[0], sy * e[1], sz * e[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) + off


@pytest.fixture(scope="module")
def setup():
    cell = CellConfig.load()
    kl = ArmKinematics.for_cell(cell, "left_arm")
    kr = ArmKinematics.for_cell(cell, "right_arm")
    return cell, kl, kr


def scene(cell, kr, held=None):
    off = np.array([0.2, -0.1, 0.3])  # geometry away from the mesh frame origin
    T = make_pose([0.0, 0.1, 0.015]) @ make_pose(-off)
    return CollisionScene(
        bodies=[table_body(cell.table_size), Body("stick", T, meshes=[box([0.4, 0.03, 0.03], off)]),
                Body("board", make_pose([-0.2, -0.2, 0.1]), meshes=[box([0.02, 0.3, 0.2])])],
        other_arms=[OtherArm(kr, [cell.arms["right_arm"].home])], held=held)


def test_agrees_with_pybullet(setup):
    cell, kl, kr = setup
    held = HeldPart(Body("held", np.eye(4), meshes=[box([0.2, 0.03, 0.03])]), make_pose([0, 0, 0.0]))
    sc = scene(cell, kr, held)
    coal_c, pb_c = CoalChecker(kl, sc), PybulletChecker(kl, sc)
    rng = np.random.default_rng(11)
    n, agree, hits = 250, 0, 0
    for _ in range(n):
        q = rng.uniform(kl.lower, kl.upper)
        a = coal_c.in_collision(q)
        agree += a == pb_c.in_collision(q)
        hits += a
    pb_c.close()
    assert agree / n >= 0.99
    assert 0.05 < hits / n < 0.95  # the sample covers both outcomes


def test_home_is_free_and_held_part_counts(setup):
    cell, kl, kr = setup
    q = cell.arms["left_arm"].home
    assert not CoalChecker(kl, scene(cell, kr)).in_collision(q)
    T_tool = kl.fk(q)
    # a block hanging 0.25 m below the tool reaches into the table
    held = HeldPart(Body("long", np.eye(4), meshes=[box([0.03, 0.03, 0.5])]), make_pose([0, 0, 0.25]))
    c = CoalChecker(kl, scene(cell, kr, held))
    assert T_tool[2, 3] < 0.5 and c.in_collision(q)
    assert ("held" not in str(c.colliding_pairs(q))) and any("long" in p for p in c.colliding_pairs(q))


def test_allowed_pairs_and_point_clouds(setup):
    cell, kl, kr = setup
    q = cell.arms["left_arm"].home
    T_tool = kl.fk(q)
    # 3 cm wide: the open fingers (about 88 mm apart) straddle it; 15 cm wide: the fingers hit it
    narrow = Body("narrow", make_pose(T_tool[:3, 3]), meshes=[box([0.03, 0.03, 0.03])])
    assert not CoalChecker(kl, CollisionScene(bodies=[narrow])).in_collision(q)
    obstacle = Body("blocker", make_pose(T_tool[:3, 3]), meshes=[box([0.15, 0.15, 0.05])])
    sc = CollisionScene(bodies=[obstacle])
    assert CoalChecker(kl, sc).in_collision(q)
    sc_allowed = CollisionScene(bodies=[obstacle], allowed={frozenset(("gripper", "blocker"))})
    assert not CoalChecker(kl, sc_allowed).in_collision(q)
    cloud = Body("cloud", make_pose(T_tool[:3, 3]), points=np.random.default_rng(0).uniform(-0.07, 0.07, (500, 3)),
                 octree_resolution=0.01)
    assert CoalChecker(kl, CollisionScene(bodies=[cloud])).in_collision(q)


def _tools_meeting(setup):
    """Both arms' configurations with their tools top-down at the same point above the table centre."""
    cell, kl, kr = setup
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = [0.0, 0.0, 0.25]
    ql = kl.ik(T, cell.arms["left_arm"].home).q
    qr = kr.ik(T, cell.arms["right_arm"].home).q
    assert ql is not None and qr is not None
    return ql, qr


def test_other_arm_is_an_obstacle(setup):
    cell, kl, kr = setup
    ql, qr = _tools_meeting(setup)
    assert not CoalChecker(kl, CollisionScene(other_arms=[OtherArm(kr, [cell.arms["right_arm"].home])])).in_collision(ql)
    assert CoalChecker(kl, CollisionScene(other_arms=[OtherArm(kr, [qr])])).in_collision(ql)
    # a planned motion: any of its configurations blocks
    motion = [cell.arms["right_arm"].home, qr]
    assert CoalChecker(kl, CollisionScene(other_arms=[OtherArm(kr, motion)])).in_collision(ql)


def test_the_other_arms_motion_blocks_between_its_samples_and_stays_a_few_geometries(setup):
    cell, kl, kr = setup
    ql, qr = _tools_meeting(setup)
    swing = np.array([0.7, 0, 0, 0, 0, 0])  # the right arm's base turns through qr, where the left arm's tool is
    qa, qb = qr + swing, qr - swing
    for q in (qa, qb):  # neither end touches the left arm
        assert not CoalChecker(kl, CollisionScene(other_arms=[OtherArm(kr, [q])])).in_collision(ql)
    assert CoalChecker(kl, CollisionScene(other_arms=[OtherArm(kr, [qa, qb])])).in_collision(ql)
    # a timed trajectory of 500 samples is a few swept hulls, not 500 copies of the arm
    dense = list(np.linspace(qa, qb, 500))
    checker = CoalChecker(kl, CollisionScene(other_arms=[OtherArm(kr, dense)]))
    assert checker.in_collision(ql)
    assert sum(o.startswith("other:") for o in checker.owner) < 80


def test_padding_keeps_clearance_from_parts_not_from_the_table_or_itself(setup):
    cell, kl, kr = setup
    q = np.asarray(cell.arms["left_arm"].home)
    free = CollisionScene(bodies=[table_body(cell.table_size)], other_arms=[OtherArm(kr, [cell.arms["right_arm"].home])])
    assert not CoalChecker(kl, free, padding=0.05).in_collision(q)  # the links and the table are close by design
    tool = kl.fk(q)[:3, 3]
    for dy in np.linspace(0.2, 0.0, 81):  # a small block beside the gripper, moved in until ~1 cm away
        block = Body("block", make_pose(tool + [0.0, dy, 0.08]), meshes=[box([0.02, 0.02, 0.02])])
        sc = CollisionScene(bodies=[block])
        d = CoalChecker(kl, sc).min_distance(q)
        if 0.005 < d < 0.015:
            break
    else:
        pytest.fail("no block position 5-15 mm from the gripper")
    assert not CoalChecker(kl, sc).in_collision(q)
    assert CoalChecker(kl, sc, padding=0.02).in_collision(q)
