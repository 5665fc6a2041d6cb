"""Foundation integration: cell_sim + both drivers through the orchestrator in their own ROS domain."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from sensor_msgs.msg import JointState

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.ros.framework import QOS_SENSOR, JsonServiceError
from m2s_ros.ros.orchestrator import NodeStartError, Orchestrator
from m2s_ros.ros.testing import running_cell

pytestmark = pytest.mark.integration
DOMAIN = 41
ARMS = ("left_arm", "right_arm")


def _names(arm: str) -> list[str]:
    return CellConfig.load().arms[arm].joint_names


def _state(cell, arm: str) -> np.ndarray:
    msg = cell.wait_for_message(f"/{arm}/joint_states", JointState, timeout=5, qos=QOS_SENSOR)
    assert msg is not None, f"no joint states from {arm}"
    by_name = dict(zip(msg.name, msg.position))
    return np.array([by_name[n] for n in _names(arm)])


def _trajectory(arm: str, q0: np.ndarray, q1: np.ndarray, duration: float = 1.5, n: int = 16) -> dict:
    ts = np.linspace(0.0, duration, n)
    s = ts / duration
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5  # smooth: zero velocity and acceleration at both ends
    points = [{"positions": list(q0 + (q1 - q0) * b), "time_from_start": float(t)} for t, b in zip(ts, blend)]
    return {"schema": "joint_trajectory", "joint_names": _names(arm), "points": points}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    with running_cell(nodes=["cell_sim", "left_arm_driver", "right_arm_driver"], domain_id=DOMAIN,
                      run_dir=tmp_path_factory.mktemp("cellrun"), backoff_s=0.2) as c:
        yield c


def test_each_arm_executes_a_trajectory_to_its_goal(cell):
    for arm, delta in zip(ARMS, (0.3, -0.3)):
        q0 = _state(cell, arm)
        q1 = q0 + np.array([delta, 0.2, -0.2, 0.0, 0.1, 0.3])
        rep = cell.call_json(f"/{arm}/execute", {"trajectory": _trajectory(arm, q0, q1)}, timeout=20)
        assert rep["final_error"] < 0.01
        time.sleep(0.2)
        assert np.max(np.abs(_state(cell, arm) - q1)) < 0.02


def test_gripper_closes_and_opens(cell):
    assert cell.call_setbool("/left_arm/gripper", True)[0]
    assert cell.call_setbool("/left_arm/gripper", False)[0]


def test_bad_requests_are_refused_and_nodes_stay_up(cell):
    arm = "left_arm"
    rep = cell.call_json_raw(f"/{arm}/execute", "{'trajectory': [1, 2,")
    assert rep["ok"] is False and rep["error"]["code"] == "bad_request"
    q0 = _state(cell, arm)
    q_bad = q0.copy()
    q_bad[1] = 2.5  # past joint 2's upper limit (2.0944)
    with pytest.raises(JsonServiceError) as e:
        cell.call_json(f"/{arm}/execute", {"trajectory": _trajectory(arm, q0, q_bad)}, timeout=10)
    assert e.value.code == "trajectory_position_limit" and "left_joint2" in e.value.message
    assert np.max(np.abs(_state(cell, arm) - q0)) < 0.01, "a refused trajectory must not move the arm"
    for node in ("cell_sim", "left_arm_driver", "right_arm_driver"):
        assert cell.orchestrator.node(node).alive()
        assert cell.call_trigger(f"/{node}/health")[0]


def test_killed_driver_is_restarted_by_the_orchestrator(cell):
    node = cell.orchestrator.node("right_arm_driver")
    old_pid = node.pid
    os.kill(old_pid, signal.SIGKILL)
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline:
        if node.pid != old_pid and node.alive() and cell.orchestrator.is_ready("right_arm_driver", timeout=1.0):
            break
        time.sleep(0.3)
    assert node.pid != old_pid and node.restarts == 1
    assert _state(cell, "right_arm").shape == (6,)
    log = (cell.orchestrator.run_dir / "orchestrator.jsonl").read_text()
    assert '"event": "restarted"' in log and '"node": "right_arm_driver"' in log


def test_a_node_that_cannot_start_fails_with_its_log(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    cell:\n      seed: 1\n")
    orch = Orchestrator(nodes=["cell_sim"], config=bad, domain_id=DOMAIN + 1, run_dir=tmp_path / "run")
    with pytest.raises(NodeStartError) as e:
        orch.start(timeout=60)
    assert "cell_sim" in str(e.value) and "missing key" in str(e.value)
