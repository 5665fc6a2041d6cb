"""Crash-only executive: a run's state exists before its first motion (a crash mid-step 1 resumes it), and a `job`
set at run time survives a kill -9 of the node (the orchestrator restarts it with the cell's run folder)."""
from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import pytest

DOMAIN = 66  # not 62: test_faults_nodes (same run) leaves its services in the DDS graph for a while


def test_a_new_run_has_state_before_the_first_motion_and_a_failed_one_is_continued(tmp_path, monkeypatch):
    pytest.importorskip("rclpy")
    from m2s_ros.core.assembly.job import Job
    from m2s_ros.nodes.assembly_executive import AssemblyExecutive

    monkeypatch.setenv("M2S_CELL_RUN_DIR", str(tmp_path / "cell"))
    fake = SimpleNamespace(run_root=tmp_path, resume_failed=True)
    job = Job(name="j", item="generated:demo_stool")
    rec, resumed = AssemblyExecutive._record_for(fake, job)
    assert not resumed and rec.load_state() == {"done_steps": [], "complete": False, "ended": False, "job": "j",
                                                "job_key": job.key(), "cell": str(tmp_path / "cell")}
    # killed now (nothing done, nothing ended): the next /assemble resumes this run
    rec2, resumed2 = AssemblyExecutive._record_for(fake, job)
    assert resumed2 and rec2.root == rec.root
    # ended failed (a fault cost a step): the same job in the same bring-up goes on from the world as it is
    rec.save_state({**rec.load_state(), "done_steps": [5], "ended": True})
    rec3, resumed3 = AssemblyExecutive._record_for(fake, job)
    assert resumed3 and rec3.root == rec.root
    # ... but not another job under the same name, another bring-up, or with resume_failed off
    other = Job(name="j", item="generated:demo_stool", layout_seed=7)
    assert other.key() != job.key()
    assert not AssemblyExecutive._record_for(fake, other)[1]
    for env, resume in ((str(tmp_path / "cell2"), True), (str(tmp_path / "cell"), False)):
        Path(tmp_path / "j" / "current.txt").write_text(str(rec.root))
        monkeypatch.setenv("M2S_CELL_RUN_DIR", env)
        fake.resume_failed = resume
        assert not AssemblyExecutive._record_for(fake, job)[1]
    # a finished run is never resumed
    monkeypatch.setenv("M2S_CELL_RUN_DIR", str(tmp_path / "cell"))
    fake.resume_failed = True
    Path(tmp_path / "j" / "current.txt").write_text(str(rec.root))
    rec.save_state({**rec.load_state(), "complete": True})
    assert not AssemblyExecutive._record_for(fake, job)[1]


class _Planner:
    """A motion planner's replies as the executive sees them; `restart()` forgets the scene, as a kill -9 does."""

    def __init__(self) -> None:
        self.pid, self.scenes, self.scene_id, self.calls = 1, [], "", []

    def restart(self) -> None:
        self.pid, self.scene_id = self.pid + 1, ""

    def client(self, service: str):
        def call(payload, timeout=0.0, resend_s=None, abort=None):
            self.calls.append(service)
            if service.endswith("set_scene"):
                self.scenes.append(payload)
                self.scene_id = f"{self.pid}.{len(self.scenes)}"
                return {"ok": True, "parts": [], "held": {}, "scene_id": self.scene_id}
            return {"ok": True, "kind": "move", "segments": [], "scene_id": self.scene_id}
        return SimpleNamespace(call=call, resends=0)


def test_a_restarted_planner_gets_the_scene_again_before_its_plan_is_used(tmp_path):
    pytest.importorskip("rclpy")
    from m2s_ros.core.assembly.run_record import RunRecord
    from m2s_ros.nodes.assembly_executive import RosCellPort

    planner = _Planner()
    node = SimpleNamespace(hardware=False, json_client_cached=planner.client)
    port = RosCellPort(node, SimpleNamespace(job=SimpleNamespace(name="j")), RunRecord(tmp_path))
    port._send_scene({"parts": ["the world as last known"], "held": {}})
    assert port._json("/motion_planner/plan_move", {"arm": "left_arm"})["scene_id"] == "1.1"
    assert planner.calls == ["/motion_planner/set_scene", "/motion_planner/plan_move"]
    planner.restart()  # killed between the scene and the next plan: that plan was made in an empty world
    rep = port._json("/motion_planner/plan_move", {"arm": "left_arm"})
    assert rep["scene_id"] == "2.2" and planner.scenes[-1] == planner.scenes[0]
    assert planner.calls[2:] == ["/motion_planner/plan_move", "/motion_planner/set_scene", "/motion_planner/plan_move"]
    events = [e for e in port.record.events() if e["event"] == "planner_scene_resent"]
    assert len(events) == 1 and events[0]["planned_in"] == "" and events[0]["was"] == "1.1"


@pytest.mark.integration
def test_a_job_set_at_run_time_survives_a_restart(tmp_path):
    pytest.importorskip("rclpy")
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters

    from m2s_ros.ros.testing import running_cell

    with running_cell(nodes=["assembly_executive"], domain_id=DOMAIN, run_dir=tmp_path / "cell",
                      backoff_s=0.2) as cell:
        req = SetParameters.Request()
        req.parameters = [Parameter(name="job", value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                                     string_value="config/jobs/stool_gt.yaml"))]
        res = cell._call(SetParameters, "/assembly_executive/set_parameters", req, 10.0)
        assert res.results[0].successful
        assert (tmp_path / "cell" / "assembly_executive.params.json").exists()
        cell.kill_and_wait("assembly_executive", 90)
        get = GetParameters.Request()
        get.names = ["job"]
        res = cell._call(GetParameters, "/assembly_executive/get_parameters", get, 10.0)
        assert res.values[0].string_value == "config/jobs/stool_gt.yaml"

        # a node the orchestrator gave up on: /assembly/status says the cell is unhealthy
        import json

        from std_msgs.msg import String

        from m2s_ros.ros.framework import QOS_LATCHED

        (tmp_path / "cell" / "health.json").write_text(json.dumps({"healthy": False, "gave_up": ["motion_planner"]}))
        deadline = time.monotonic() + 30
        status = {}
        while time.monotonic() < deadline and status.get("cell", {}).get("healthy", True):
            msg = cell.wait_for_message("/assembly/status", String, timeout=5, qos=QOS_LATCHED)
            status = json.loads(msg.data) if msg is not None else {}
        assert status["cell"] == {"healthy": False, "gave_up": ["motion_planner"]}


@pytest.mark.integration
def test_a_killed_simulator_comes_back_with_its_world(tmp_path):
    pytest.importorskip("rclpy")
    import trimesh

    from m2s_ros.core.geometry import make_pose, pose_to_json
    from m2s_ros.ros.testing import running_cell

    box = tmp_path / "box.obj"
    trimesh.creation.box([0.03, 0.03, 0.03]).export(box)
    with running_cell(nodes=["cell_sim"], domain_id=DOMAIN, run_dir=tmp_path / "cell", backoff_s=0.2) as cell:
        cell.call_json("/sim/spawn", {"parts": [
            {"id": "a", "mesh": str(box), "pose": pose_to_json(make_pose([0.0, 0.1, 0.0155]))},
            {"id": "b", "mesh": str(box), "pose": pose_to_json(make_pose([0.0, 0.1, 0.3]))}]}, timeout=60)
        cell.call_json("/sim/fasten", {"part": "b", "to": "a"}, timeout=20)
        # the design after that fastening: b sits on a (b is now 27 cm above it)
        cell.call_json("/sim/set_design", {"parts": [
            {"id": "a", "mesh": str(box)}, {"id": "b", "mesh": str(box), "pose": pose_to_json(make_pose([0, 0, 0.03]))}],
            "connections": [["a", "b"]]}, timeout=60)
        time.sleep(1.5)  # the world is saved every 0.25 s
        assert (tmp_path / "cell" / "cell_sim.world.json").exists()
        cell.kill_and_wait("cell_sim", 120)
        st = cell.call_json("/sim/status", {}, timeout=30)
        assert sorted(st["parts"]) == ["a", "b"]
        reply = cell.call_json("/sim/fasten", {"part": "b", "to": "a"}, timeout=20, check=False)
        assert not reply["ok"] and "already joined" in reply["error"]["message"]  # still joined: refused
        # the restarted simulator still judges by the design: b, 27 cm off its place on a, is not fastened
        cell.call_json("/sim/unfasten", {"part": "b", "to": "a"}, timeout=20)
        reply = cell.call_json("/sim/fasten", {"part": "b", "to": "a"}, timeout=20, check=False)
        assert not reply["ok"] and reply["error"]["code"] == "off_target", reply


def test_a_wait_on_a_node_learns_from_the_orchestrator_that_it_died_or_restarted(tmp_path, monkeypatch):
    pytest.importorskip("rclpy")
    import json

    from m2s_ros.nodes.assembly_executive import AssemblyExecutive

    health = tmp_path / "health.json"

    def write(alive: bool, pid: int) -> None:
        health.write_text(json.dumps({"nodes": {"left_arm_driver": {"alive": alive, "pid": pid}}}))

    monkeypatch.delenv("M2S_CELL_RUN_DIR", raising=False)
    assert AssemblyExecutive.death_watch(None, "left_arm_driver")() is None  # unsupervised: never fires
    monkeypatch.setenv("M2S_CELL_RUN_DIR", str(tmp_path))
    write(True, 10)
    lost = AssemblyExecutive.death_watch(None, "left_arm_driver")
    assert lost() is None
    health.write_text("{half a fi")  # the orchestrator mid-write: no verdict
    assert lost() is None
    write(False, 10)
    assert "died" in lost()
    write(True, 11)
    assert "restarted (pid 10 -> 11)" in lost()
    assert AssemblyExecutive.death_watch(None, "no_such_node")() is None
