"""FK/IK of both arms: round trips, limits, nearest solution, agreement with pybullet's FK."""
import numpy as np
import pytest

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.planning.kinematics import ArmKinematics


@pytest.fixture(scope="module")
def cell():
    return CellConfig.load()


@pytest.mark.parametrize("arm", ["left_arm", "right_arm"])
def test_fk_ik_round_trip(cell, arm):
    kin = ArmKinematics.for_cell(cell, arm)
    rng = np.random.default_rng(3)
    for _ in range(15):
        q = rng.uniform(np.maximum(kin.lower, -2.5), np.minimum(kin.upper, 2.5))
        T = kin.fk(q)
        res = kin.ik(T, q + rng.normal(0, 0.2, 6))
        assert res.q is not None, res.reason
        assert kin.within_limits(res.q)
        T2 = kin.fk(res.q)
        assert np.linalg.norm(T2[:3, 3] - T[:3, 3]) < 5e-4
        assert np.linalg.norm(T2[:3, :3] - T[:3, :3]) < 5e-3


def test_ik_prefers_the_current_branch(cell):
    kin = ArmKinematics.for_cell(cell, "left_arm")
    q = np.array([0.3, -0.4, -0.8, 0.2, 1.1, -0.5])
    res = kin.ik(kin.fk(q), q + 0.05)
    assert np.allclose(res.q, q, atol=1e-2)
    # joint 6 spans two turns: a solution 2 pi away is shifted back next to the current configuration
    far = q.copy()
    far[5] += 2 * np.pi
    assert abs(kin.nearest_equivalent(far, q)[5] - q[5]) < 1e-9


def test_tool_point_and_base_from_config(cell):
    for arm in cell.arms:
        kin = ArmKinematics.for_cell(cell, arm)
        q = cell.arms[arm].home
        T_gb = kin.fk(q, "xarm_gripper_base_link")
        T_tool = kin.fk(q)
        assert np.allclose(T_tool[:3, 3], T_gb[:3, 3] + cell.tool_offset * T_gb[:3, 2], atol=1e-9)
        assert np.allclose(kin.fk(q, "link_base"), cell.arms[arm].base, atol=1e-9)


def test_unreachable_pose_gives_reason(cell):
    kin = ArmKinematics.for_cell(cell, "left_arm")
    T = np.eye(4)
    T[:3, 3] = [1.5, 0.0, 0.2]
    res = kin.ik(T, cell.arms["left_arm"].home, n_seeds=4)
    assert res.q is None and res.reason == "no_ik"


def test_fk_matches_pybullet(cell):
    import pybullet as p
    from scipy.spatial.transform import Rotation

    kin = ArmKinematics.for_cell(cell, "right_arm")
    cid = p.connect(p.DIRECT)
    try:
        B = kin.T_world_base
        rid = p.loadURDF(str(kin.urdf), B[:3, 3], Rotation.from_matrix(B[:3, :3]).as_quat(), useFixedBase=True,
                         physicsClientId=cid)
        joints = {p.getJointInfo(rid, j, physicsClientId=cid)[1].decode(): j for j in range(p.getNumJoints(rid, physicsClientId=cid))}
        links = {p.getJointInfo(rid, j, physicsClientId=cid)[12].decode(): j for j in range(p.getNumJoints(rid, physicsClientId=cid))}
        rng = np.random.default_rng(0)
        for _ in range(10):
            q = rng.uniform(kin.lower, kin.upper)
            for i in range(6):
                p.resetJointState(rid, joints[f"joint{i + 1}"], q[i], physicsClientId=cid)
            ls = p.getLinkState(rid, links["xarm_gripper_base_link"], computeForwardKinematics=True, physicsClientId=cid)
            assert np.allclose(ls[4], kin.fk(q, "xarm_gripper_base_link")[:3, 3], atol=1e-6)
    finally:
        p.disconnect(cid)
