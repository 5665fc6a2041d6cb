"""The motion_planner node over ROS (its own domain): set_scene, plan_pick, plan_place, plan_move, error replies."""
import numpy as np
import pytest

from m2s_ros.core.geometry import make_pose, pose_from_rpy, pose_to_json
from m2s_ros.core.schemas import validate

DOMAIN_ID = 34
OFF = np.array([0.1, 0.2, 0.3])


def box(ext):
    e = np.asarray(ext) / 2
    return (np.array([[sx * e[0], sy * e[1], sz * e[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) + OFF).tolist()


def at(xyz, yaw):
    return pose_to_json(pose_from_rpy(xyz, [0, 0, yaw]) @ make_pose(-OFF))


def segment(plan, name):
    """The trajectory of a plan_result's segment (each trajectory is in the reply once, in its segment)."""
    return next(s["trajectory"] for s in plan["segments"] if s["name"] == name)


@pytest.mark.integration
def test_motion_planner_node():
    from visualization_msgs.msg import MarkerArray

    from m2s_ros.ros.framework import JsonServiceError
    from m2s_ros.ros.testing import running_cell

    with running_cell(nodes=["motion_planner"], domain_id=DOMAIN_ID) as cell:
        rep = cell.call_json("/motion_planner/set_scene", {
            "schema": "plan_scene_request",
            "parts": [{"id": "stick", "pose": at([-0.15, 0.15, 0.015], 0.5), "meshes": [{"vertices": box([0.4, 0.03, 0.03])}]},
                      {"id": "board", "pose": at([0.2, -0.15, 0.1], 0.3), "meshes": [{"vertices": box([0.3, 0.02, 0.2])}]}]},
            timeout=30.0)
        assert rep["parts"] == ["board", "stick"]
        pick = cell.call_json("/motion_planner/plan_pick", {"arm": "left_arm", "part": "stick"}, timeout=60.0)
        validate(pick, "plan_result")
        assert [s["name"] for s in pick["segments"]] == ["open_gripper", "approach", "grasp", "close_gripper", "lift"]
        for key in ("approach", "lift"):
            validate(segment(pick, key), "joint_trajectory")
        q_lift = segment(pick, "lift")["points"][-1]["positions"]
        place = cell.call_json("/motion_planner/plan_place", {
            "arm": "left_arm", "target_pose": at([-0.05, 0.28, 0.015], 1.4),
            "object_in_tool": pick["object_in_tool"], "q_start": q_lift}, timeout=60.0)
        validate(place, "plan_result")
        assert [s["name"] for s in place["segments"]] == ["carry", "insert", "open_gripper", "retreat"]
        # the part seen 5 mm off in the hand: the place is planned so that the part as seen lands on the target
        from m2s_ros.core.cell_config import CellConfig
        from m2s_ros.core.geometry import pose_from_json
        from m2s_ros.core.planning.kinematics import ArmKinematics

        kin = ArmKinematics.for_cell(CellConfig.load(), "left_arm")
        held = pose_from_json(pick["held_pose"])
        assert np.allclose(held, kin.fk(np.array(q_lift)) @ pose_from_json(pick["object_in_tool"]["T_tool_mesh"]),
                           atol=1e-6)
        seen = held.copy()
        seen[:3, 3] += [0.005, 0.0, 0.0]
        replaced = cell.call_json("/motion_planner/plan_place", {
            "arm": "left_arm", "target_pose": at([-0.05, 0.28, 0.015], 1.4), "object_in_tool": pick["object_in_tool"],
            "seen_pose": pose_to_json(seen), "q_start": q_lift}, timeout=60.0)
        target = pose_from_json(at([-0.05, 0.28, 0.015], 1.4))
        in_hand = np.linalg.inv(kin.fk(np.array(q_lift))) @ seen
        lands = [kin.fk(np.array(segment(pl, "insert")["points"][-1]["positions"])) @ in_hand for pl in (place, replaced)]
        miss = [float(np.linalg.norm(L[:3, 3] - target[:3, 3])) for L in lands]
        assert miss[1] < 0.001 and abs(miss[0] - 0.005) < 0.001, miss
        # the right arm plans around the left arm's registered motion; an unreachable goal is an error reply
        move = cell.call_json("/motion_planner/plan_move", {"arm": "right_arm",
                                                            "goal_joints": [0.3, -0.5, -0.7, 0.0, 1.2, 0.0]}, timeout=60.0)
        assert segment(move, "move")["joint_names"][0] == "right_joint1"
        with pytest.raises(JsonServiceError) as e:
            cell.call_json("/motion_planner/plan_move", {"arm": "right_arm", "goal_pose": pose_to_json(make_pose([2.0, 0, 0.3]))},
                           timeout=60.0)
        assert e.value.code == "no_ik"
        bad = cell.call_json("/motion_planner/plan_pick", {"arm": "left_arm", "part": "nothing"}, timeout=30.0, check=False)
        assert bad["ok"] is False and bad["error"]["code"] == "unknown_part"
        import threading

        got = []
        waiter = threading.Thread(target=lambda: got.append(
            cell.wait_for_message("/motion_planner/path_markers", MarkerArray, timeout=20.0)))
        waiter.start()
        import time

        time.sleep(1.0)  # let the subscription match
        cell.call_json("/motion_planner/plan_move", {"arm": "left_arm", "goal_joints": [0.0, -0.6, -0.6, 0.0, 1.2, 0.0],
                                                     "q_start": segment(place, "retreat")["points"][-1]["positions"]}, timeout=60.0)
        waiter.join()
        assert got and got[0] is not None and len(got[0].markers[0].points) > 2
