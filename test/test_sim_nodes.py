"""cell_sim and both arm drivers as ROS processes (one bring-up for the module): topics, services, refusals."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import trimesh

pytestmark = pytest.mark.integration

rclpy = pytest.importorskip("rclpy")

from sensor_msgs.msg import CameraInfo, Image, JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from m2s_ros.core.cell_config import CellConfig  # noqa: E402
from m2s_ros.core.geometry import make_pose, pose_from_json, pose_to_json  # noqa: E402
from m2s_ros.ros.framework import QOS_LATCHED, JsonServiceError  # noqa: E402
from m2s_ros.ros.testing import running_cell  # noqa: E402

CELL = CellConfig.load()
DOMAIN = 36


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    with running_cell(nodes=["cell_sim", "left_arm_driver", "right_arm_driver"], domain_id=DOMAIN,
                      run_dir=run_dir) as c:
        yield c


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "box.obj"
    trimesh.creation.box([0.03, 0.03, 0.03]).export(path)
    return str(path)


def traj(arm: str, q0, q1, T: float = 1.0) -> dict:
    from m2s_ros.core.drivers.trajectory_validation import cosine_move

    return cosine_move(CELL.arms[arm].joint_names, q0, q1, T, 11).to_json()


def joints(cell, arm: str) -> np.ndarray:
    # generous: a new subscription's discovery can take seconds on a loaded machine
    m = cell.wait_for_message(f"/{arm}/joint_states", JointState, 15.0)
    assert m is not None, f"no joint states from {arm} within 15 s"
    return np.array(m.position[:6])


def test_joint_states_rate_and_names(cell):
    got = []
    sub = cell.node.create_subscription(JointState, "/left_arm/joint_states", lambda m: got.append(time.monotonic()), 10)
    t_end = time.monotonic() + 5.0
    while not got and time.monotonic() < t_end:  # discovery first
        time.sleep(0.02)
    time.sleep(2.0)
    cell.node.destroy_subscription(sub)
    span = got[-1] - got[0]
    assert (len(got) - 1) / span >= 45  # >= 50 Hz nominal (60), some slack for a loaded machine
    m = cell.wait_for_message("/right_arm/joint_states", JointState, 5.0)
    assert list(m.name) == [f"right_joint{i}" for i in range(1, 7)] + ["right_gripper"]


def test_execute_both_arms_and_status(cell):
    for arm in ("left_arm", "right_arm"):
        q0 = joints(cell, arm)
        q1 = CELL.arms[arm].home + np.array([0.3, 0.2, -0.2, 0.2, -0.2, 0.4])
        r = cell.call_json(f"/{arm}/execute", {"trajectory": traj(arm, q0, q1)}, timeout=20)
        assert r["final_error"] < 0.01
        np.testing.assert_allclose(joints(cell, arm), q1, atol=0.01)
        st = cell.wait_for_message(f"/{arm}/status", String, 5.0, qos=QOS_LATCHED)
        st = json.loads(st.data)
        assert st["schema"] == "arm_status" and st["state"] in ("idle", "moving") and st["arm"] == arm


def test_refusals_keep_nodes_up(cell):
    q0 = joints(cell, "left_arm")
    bad = traj("left_arm", q0, q0 + np.array([0, 0, 1.0, 0, 0, 0]))  # joint 3 beyond 0.19 rad
    with pytest.raises(JsonServiceError) as e:
        cell.call_json("/left_arm/execute", {"trajectory": bad})
    assert e.value.code == "trajectory_position_limit"
    r = cell.call_json_raw("/left_arm/execute", "{broken")
    assert r["ok"] is False and r["error"]["code"] == "bad_request"
    np.testing.assert_allclose(joints(cell, "left_arm"), q0, atol=2e-3)  # nothing moved
    assert cell.call_trigger("/left_arm_driver/health")[0]


def test_stop_and_gripper(cell):
    ok, msg = cell.call_trigger("/right_arm/stop")
    assert ok and "ms" in msg
    ok, msg = cell.call_setbool("/right_arm/gripper", True, timeout=5)
    assert ok
    m = cell.wait_for_message("/right_arm/joint_states", JointState, 5.0)
    assert m.position[6] > 0.8 * CELL.limits.gripper_closed
    assert cell.call_setbool("/right_arm/gripper", False, timeout=5)[0]


def test_spawn_fasten_poses_camera_snapshot(cell, box, tmp_path):
    T = make_pose([0.0, 0.1, 0.0155])
    r = cell.call_json("/sim/spawn", {"parts": [{"id": "a", "mesh": box, "pose": pose_to_json(T)},
                                                {"id": "b", "mesh": box, "pose": pose_to_json(make_pose([0.0, 0.1, 0.5]))}]})
    assert r["indices"] == {"a": 0, "b": 1}
    T_b = pose_from_json(cell.call_json("/sim/fasten", {"part": "b", "to": "a"})["pose"])
    assert T_b[2, 3] > 0.1  # still in the air when fastened
    with pytest.raises(JsonServiceError):
        cell.call_json("/sim/fasten", {"part": "zz", "to": "a"})
    def rel_pose():
        time.sleep(0.3)
        m = cell.wait_for_message("/sim/part_poses", String, 5.0)
        poses = {p["id"]: p for p in json.loads(m.data)["parts"]}
        assert poses["b"]["fastened_to"] == "a"
        Ta, Tb = (pose_from_json(poses[k]["pose"]) for k in "ab")
        return np.linalg.inv(Ta) @ Tb

    r1, r2 = rel_pose(), rel_pose()
    # one rigid body, up to the fixed constraint's softness: the pair, b held 0.4 m up, wobbled 0.15 deg between two
    # samples in a loaded clean-clone run (0.1 deg was the old entry-wise bound)
    d = np.linalg.inv(r1) @ r2
    assert np.linalg.norm(d[:3, 3]) < 0.002
    assert np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0))) < 0.5
    assert r1[2, 3] > 0.07  # b is held up above a, not resting on it (0.03)
    cell.call_json("/sim/unfasten", {"part": "b"})
    img = cell.wait_for_message("/camera/depth/image_raw", Image, 5.0)
    assert img.encoding == "32FC1" and (img.width, img.height) == (CELL.camera.width, CELL.camera.height)
    depth = np.frombuffer(bytes(img.data), np.float32).reshape(img.height, img.width)
    assert 0.8 < float(np.median(depth[depth > 0])) < 2.0  # metres
    info = cell.wait_for_message("/camera/color/camera_info", CameraInfo, 5.0)
    assert info.k[0] == CELL.camera.fx
    out = tmp_path / "snap.png"
    cell.call_json("/sim/snapshot", {"path": str(out)})
    assert out.stat().st_size > 1000
    ok, _ = cell.call_trigger("/sim/clear")
    assert ok and cell.call_json("/sim/status", {})["parts"] == []


def test_set_joints_and_reset(cell):
    q = CELL.arms["left_arm"].home + 0.1
    cell.call_json("/sim/set_joints", {"arm": "left_arm", "positions": q.tolist()})
    time.sleep(0.2)
    np.testing.assert_allclose(joints(cell, "left_arm"), q, atol=5e-3)
    r = cell.call_json("/sim/reset", {"seed": 3})
    assert r["seed"] == 3
    time.sleep(0.2)
    np.testing.assert_allclose(joints(cell, "left_arm"), CELL.arms["left_arm"].home, atol=5e-3)
    st = cell.call_json("/sim/status", {})
    assert st["real_time_factor"] > 0.3


def test_joint_trajectory_topic_and_stop_mid_motion(cell):
    import threading

    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    arm = "left_arm"
    q0 = joints(cell, arm)
    q1 = q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    msg = JointTrajectory()
    msg.joint_names = CELL.arms[arm].joint_names
    for t, q in ((0.0, q0), (1.0, q1)):
        pt = JointTrajectoryPoint()
        pt.positions = [float(v) for v in q]
        pt.time_from_start = Duration(sec=int(t), nanosec=int((t % 1) * 1e9))
        msg.points.append(pt)
    pub = cell.publisher(f"/{arm}/joint_trajectory", JointTrajectory)
    t_end = time.monotonic() + 5
    while pub.get_subscription_count() == 0 and time.monotonic() < t_end:
        time.sleep(0.05)
    pub.publish(msg)
    t_end = time.monotonic() + 6
    while time.monotonic() < t_end and np.max(np.abs(joints(cell, arm) - q1)) > 0.01:
        time.sleep(0.1)
    np.testing.assert_allclose(joints(cell, arm), q1, atol=0.01)
    t_end = time.monotonic() + 5
    while time.monotonic() < t_end:  # the driver reports done once settled at the goal
        st = json.loads(cell.wait_for_message(f"/{arm}/status", String, 5.0, qos=QOS_LATCHED).data)
        if not st["busy"]:
            break
        time.sleep(0.1)
    assert st["last_result"]["final_error"] < 0.01

    # a long move, stopped half way: execute answers "stopped", the arm stays short of the goal
    q2 = q1 + np.array([-1.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = {}

    def run():
        try:
            cell.call_json(f"/{arm}/execute", {"trajectory": traj(arm, q1, q2, T=3.0)}, timeout=20)
        except JsonServiceError as e:
            out["code"] = e.code

    th = threading.Thread(target=run)
    th.start()
    t_end = time.monotonic() + 10
    while time.monotonic() < t_end:  # the call may take a while to arrive on a loaded machine
        st = json.loads(cell.wait_for_message(f"/{arm}/status", String, 5.0, qos=QOS_LATCHED).data)
        if st["busy"]:
            break
        time.sleep(0.05)
    time.sleep(0.5)
    ok, _ = cell.call_trigger(f"/{arm}/stop")
    th.join(timeout=10)
    assert ok and out.get("code") == "stopped"
    time.sleep(0.3)
    q_stop = joints(cell, arm)
    assert abs(q_stop[0] - q2[0]) > 0.2
    time.sleep(0.3)
    np.testing.assert_allclose(joints(cell, arm), q_stop, atol=5e-3)
