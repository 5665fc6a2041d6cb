"""Standby processes: a killed node goes on in its warm spare (same arguments and log as a fresh process), a new spare
is started, the restart budget is unchanged, a spare that cannot warm is not used, and stop() leaves no process.
No ROS here (the last test, marked integration, runs a real node): the supervised module is a stand-in written to
tmp_path."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from m2s_ros.ros.orchestrator import ManagedNode, Orchestrator

FAKE = '''
import json, os, sys, time
with open(os.environ["FAKE_OUT"], "a") as f:  # what this process imported, and when
    f.write(json.dumps({"event": "import", "pid": os.getpid(), "name": __name__}) + "\\n")


def main():
    with open(os.environ["FAKE_OUT"], "a") as f:
        f.write(json.dumps({"event": "main", "pid": os.getpid(), "argv": sys.argv[1:],
                            "file": os.path.basename(sys.argv[0]), "main": sys.modules["__main__"].__spec__.name,
                            "run_dir": os.environ.get("M2S_CELL_RUN_DIR")}) + "\\n")
    print("fake node running", flush=True)
    if os.path.exists(os.environ["FAKE_DIE"]):
        time.sleep(0.2)
        return 3
    while True:
        time.sleep(1)


if __name__ == "__main__":
    sys.exit(main())
'''


def _orch(tmp_path, module: str = "m2s_fake_node", **kwargs) -> tuple[Orchestrator, ManagedNode]:
    (tmp_path / "mods").mkdir(exist_ok=True)
    (tmp_path / "mods" / f"{module}.py").write_text(FAKE)
    kwargs = {"max_restarts": 3, "backoff_s": 0.01, "restart_window_s": 60.0, "standby_delay_s": 0.0, "standby": True,
              **kwargs}
    orch = Orchestrator(nodes=["assembly_executive"], run_dir=tmp_path / "cell", **kwargs)
    orch.env.update(PYTHONPATH=str(tmp_path / "mods"), FAKE_OUT=str(tmp_path / "out.jsonl"),
                    FAKE_DIE=str(tmp_path / "die"))
    node = ManagedNode("assembly_executive", module, tmp_path / "cell" / "node.log")
    orch.nodes = [node]
    orch._spawn(node)
    return orch, node


def _records(tmp_path, event: str) -> list[dict]:
    path = tmp_path / "out.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    return [r for r in map(json.loads, lines) if r["event"] == event]


def _events(tmp_path) -> list[dict]:
    return [json.loads(line) for line in (tmp_path / "cell" / "orchestrator.jsonl").read_text().splitlines()]


def _supervise(orch: Orchestrator, until, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not until():
        assert time.monotonic() < t_end, "timed out"
        orch.supervise_once()
        time.sleep(0.02)


def _warm(node: ManagedNode, tmp_path=None):
    """The node's spare is warm (and, given tmp_path, the node itself is in main())."""
    return lambda: node.standby is not None and node.standby.warm_s is not None and (
        tmp_path is None or node.pid in [r["pid"] for r in _records(tmp_path, "main")])


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_a_killed_node_goes_on_in_its_warm_spare_and_a_new_spare_follows(tmp_path):
    orch, node = _orch(tmp_path)
    try:
        _supervise(orch, _warm(node, tmp_path))
        first, spare = node.pid, node.standby.proc.pid
        assert spare != first and node.standby.rss_kb > 0
        # the spare has run the module's code (its imports), not main()
        assert sorted(r["pid"] for r in _records(tmp_path, "import")) == sorted([first, spare])
        assert [r["pid"] for r in _records(tmp_path, "main")] == [first]
        os.kill(first, signal.SIGKILL)
        _supervise(orch, lambda: node.restarts == 1 and node.alive())
        assert node.pid == spare
        _supervise(orch, lambda: len(_records(tmp_path, "main")) == 2)
        fresh, live = _records(tmp_path, "main")
        assert live["pid"] == spare
        # the node's main() sees what a fresh `python -m MODULE ARGS` sees
        for key in ("argv", "file", "main", "run_dir"):
            assert live[key] == fresh[key], key
        assert fresh["argv"][:3] == ["--ros-args", "-r", "__node:=assembly_executive"]
        assert fresh["main"] == "m2s_fake_node" and fresh["run_dir"] == str(tmp_path / "cell")
        log = (tmp_path / "cell" / "node.log").read_text()
        assert f"(restart 1, standby pid {spare})" in log and log.count("fake node running") == 2
        # a new spare for the next death
        _supervise(orch, _warm(node))
        assert node.standby.proc.pid not in (first, spare)
        events = _events(tmp_path)
        spawns = [e for e in events if e["event"] == "spawn"]
        assert [e["standby"] for e in spawns] == [False, True] and spawns[1]["pid"] == spare
        assert orch.health()["nodes"]["assembly_executive"]["standby_pid"] == node.standby.proc.pid
    finally:
        orch.stop()


def test_stop_kills_the_node_and_its_spare(tmp_path):
    orch, node = _orch(tmp_path, module="m2s_fake_node_stop")
    _supervise(orch, _warm(node))
    pids = [node.pid, node.standby.proc.pid]
    orch.stop()
    assert all(_gone(p) for p in pids) and node.standby is None
    left = subprocess.run(["pgrep", "-f", "m2s_fake_node_stop"], capture_output=True, text=True).stdout.split()
    assert left == []


def test_the_restart_budget_gives_up_as_before_when_spares_die_too(tmp_path):
    orch, node = _orch(tmp_path)
    try:
        _supervise(orch, _warm(node, tmp_path))
        (tmp_path / "die").write_text("")  # from now on every process dies in main()
        os.kill(node.pid, signal.SIGKILL)
        _supervise(orch, lambda: node.gave_up)
        assert node.restarts == 3 and orch.health()["healthy"] is False
        assert node.standby is None  # a node that gave up keeps no spare
        events = _events(tmp_path)
        kinds = [e["event"] for e in events]
        assert kinds.count("restarted") == 3 and kinds[-1] == "gave_up"
        assert [e["standby"] for e in events if e["event"] == "spawn"][1] is True  # the first restart: the spare
        assert orch.supervise_once() == []
    finally:
        orch.stop()


def test_a_spare_that_cannot_warm_is_not_used_and_tried_once_a_restart(tmp_path):
    orch, node = _orch(tmp_path)
    orch.warm_modules[node.module] = ("m2s_no_such_module",)
    try:
        _supervise(orch, lambda: node.standby_failed and len(_records(tmp_path, "main")) == 1)
        assert "ModuleNotFoundError" in (tmp_path / "cell" / "assembly_executive.standby.log").read_text()
        old = node.pid
        os.kill(old, signal.SIGKILL)
        _supervise(orch, lambda: node.restarts == 1 and node.alive())
        _supervise(orch, lambda: len(_records(tmp_path, "main")) == 2)  # a fresh process runs the node
        assert _records(tmp_path, "main")[-1]["pid"] == node.pid
        _supervise(orch, lambda: node.standby_failed)  # its new spare fails too ...
        for _ in range(20):
            orch.supervise_once()
            time.sleep(0.02)
        events = [e["event"] for e in _events(tmp_path)]
        assert node.standby is None and events.count("standby") == 2  # ... and is not started again
    finally:
        orch.stop()


def test_a_spare_started_for_other_arguments_is_dropped(tmp_path):
    orch, node = _orch(tmp_path)
    try:
        _supervise(orch, _warm(node, tmp_path))
        spare = node.standby.proc.pid
        node.extra_args = ["-p", "job:=other.yaml"]
        os.kill(node.pid, signal.SIGKILL)
        _supervise(orch, lambda: node.restarts == 1 and node.alive())
        assert node.pid != spare and _gone(spare)
        _supervise(orch, lambda: len(_records(tmp_path, "main")) == 2)
        assert _records(tmp_path, "main")[-1]["argv"][-2:] == ["-p", "job:=other.yaml"]
    finally:
        orch.stop()


def test_standby_off_starts_no_spare(tmp_path):
    orch, node = _orch(tmp_path, standby=False)
    try:
        for _ in range(30):
            orch.supervise_once()
            time.sleep(0.02)
        assert node.standby is None and orch.standby_settled()
    finally:
        orch.stop()


def test_the_standby_entry_point_exits_on_eof_without_running_main(tmp_path):
    (tmp_path / "m2s_fake_eof.py").write_text(FAKE)
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "FAKE_OUT": str(tmp_path / "out.jsonl"),
           "FAKE_DIE": str(tmp_path / "die")}
    p = subprocess.run([sys.executable, "-m", "m2s_ros.ros.standby", "m2s_fake_eof", "--ros-args"], input=b"",
                       capture_output=True, env=env, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith(b"warm ")
    assert _records(tmp_path, "import") and not _records(tmp_path, "main")


@pytest.mark.integration
def test_a_real_node_spare_is_off_the_graph_and_goes_on_with_the_run_time_state(tmp_path):
    """The executive's spare is not on the graph; killed, the node goes on in it, with the `job` set at run time
    (restored from the cell's run folder as a fresh process restores it); a new spare follows; stop leaves none."""
    pytest.importorskip("rclpy")
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters

    from m2s_ros.ros.testing import running_cell

    def settled(orch: Orchestrator) -> None:
        t_end = time.monotonic() + 180
        while not orch.standby_settled():
            assert time.monotonic() < t_end, "no warm spare"
            time.sleep(0.2)

    with running_cell(nodes=["assembly_executive"], domain_id=73, run_dir=tmp_path / "cell", backoff_s=0.2,
                      standby=True, standby_delay_s=0.0) as cell:
        orch = cell.orchestrator
        node = orch.node("assembly_executive")
        req = SetParameters.Request()
        req.parameters = [Parameter(name="job", value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                                     string_value="config/jobs/stool_gt.yaml"))]
        assert cell._call(SetParameters, "/assembly_executive/set_parameters", req, 10.0).results[0].successful
        settled(orch)
        spare = node.standby.proc.pid
        assert orch._probe_node().get_node_names().count("assembly_executive") == 1  # the spare is not on it
        cell.kill_and_wait("assembly_executive", timeout=120)
        assert node.pid == spare
        get = GetParameters.Request()
        get.names = ["job"]
        res = cell._call(GetParameters, "/assembly_executive/get_parameters", get, 10.0)
        assert res.values[0].string_value == "config/jobs/stool_gt.yaml"
        settled(orch)
        pids = [node.pid, node.standby.proc.pid]
    assert all(_gone(p) for p in pids)
    left = subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True, text=True).stdout.split()
    assert left == []
