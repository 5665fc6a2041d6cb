"""The executive's look in the hand after a lift: a part off where the pick put it is set back down and taken again;
off again by about as much the second time, it is held where it is seen (perception had it off on the table)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from m2s_ros.core.assembly.runner import Body, StepFailure
from m2s_ros.core.geometry import make_pose, pose_to_json


class _Cell:
    """The services a pick uses; `shifts` are where each look sees the part, mm along the tool's x from the plan."""

    def __init__(self, shifts: list[float]) -> None:
        self.shifts, self.looks, self.set_backs = list(shifts), 0, 0
        self.grasp = make_pose((0.0, 0.2, 0.05))

    def client(self, service: str):
        def call(payload, timeout=0.0, resend_s=None, abort=None):
            if service == "/motion_planner/plan_pick":
                return {"ok": True, "object_in_tool": {"part": "p3"}, "held_pose": pose_to_json(np.eye(4)),
                        "grasp": {"pose": pose_to_json(self.grasp), "kind": "stick_top"}}
            if service == "/perception/locate":
                d = 1e-3 * self.shifts[self.looks]
                self.looks += 1
                return {"ok": True, "found": True, "pose": pose_to_json(make_pose((d, 0.0, 0.0))),
                        "shift_mm": 1e3 * d, "shift_xyz_mm": [1e3 * d, 0.0, 0.0], "angle_deg": 0.5,
                        "n_points": 2000, "fitness": 0.98}
            return {"ok": True, "scene_id": ""}
        return SimpleNamespace(call=call, resends=0)


def _port(tmp_path, cell: _Cell):
    pytest.importorskip("rclpy")
    from m2s_ros.core.assembly.run_record import RunRecord
    from m2s_ros.nodes.assembly_executive import RosCellPort

    node = SimpleNamespace(hardware=False, json_client_cached=cell.client, look_in_hand=True, in_hand_max_shift=0.008,
                           in_hand_keep_shift=0.03, held_by_arm={"left_arm": "p3"}, object_in_tool={},
                           sim_part_poses=lambda timeout=0.0: None)
    port = RosCellPort(node, SimpleNamespace(job=SimpleNamespace(name="j")), RunRecord(tmp_path))
    port._set_scene = lambda: None
    port._gripper = lambda arm, close: None
    port._execute = port._execute_joined = lambda *a, **k: None
    port._trajectory = lambda plan, name: {"points": [{"positions": [0.0] * 6}]}

    def set_back(arm, body, lay, seen):
        cell.set_backs += 1

    port._set_back = set_back
    port.poses["p3"] = np.eye(4)
    return port


def _events(port, name: str) -> list[dict]:
    return [e for e in port.record.events() if e["event"] == name]


def test_a_part_off_again_after_it_was_set_back_is_held_as_seen(tmp_path):
    cell = _Cell([14.0, 10.4])
    port, leg = _port(tmp_path, cell), Body("p3", [3])
    with pytest.raises(StepFailure) as e:
        port.pick("left_arm", leg)
    assert e.value.reason == "grasp_slipped" and cell.set_backs == 1
    port.pick("left_arm", leg)  # the runner's second try: off by about as much again
    assert cell.set_backs == 1 and "p3" in port.seen_in_hand  # its place is planned from where it is seen
    kept = _events(port, "held_as_seen")
    assert len(kept) == 1 and kept[0]["shift_mm"] == pytest.approx(10.4)
    assert _events(port, "in_hand_slipped")[0]["shift_tool_mm"] == [14.0, 0.0, 0.0]


def test_a_part_far_off_after_it_was_set_back_is_set_back_again(tmp_path):
    cell = _Cell([14.0, 40.0])
    port, leg = _port(tmp_path, cell), Body("p3", [3])
    for _ in range(2):
        with pytest.raises(StepFailure):
            port.pick("left_arm", leg)
    assert cell.set_backs == 2 and not _events(port, "held_as_seen")


def test_a_first_slip_is_never_kept(tmp_path):
    cell = _Cell([14.0])
    port = _port(tmp_path, cell)
    port.node.in_hand_keep_shift = 0.05
    with pytest.raises(StepFailure):
        port.pick("left_arm", Body("p3", [3]))
    assert cell.set_backs == 1 and "p3" not in port.seen_in_hand


def test_every_live_parameter_of_the_executive_reaches_the_node():
    """Each live parameter is applied to the node the port reads it from (one left out crashed a run at its
    first use)."""
    pytest.importorskip("rclpy")
    from m2s_ros.nodes.assembly_executive import PARAMS, AssemblyExecutive

    node = SimpleNamespace()
    AssemblyExecutive._apply(node, {p.name: p.default for p in PARAMS})
    missing = [p.name for p in PARAMS if p.live and p.name not in ("job", "run_root") and not hasattr(node, p.name)]
    assert not missing
