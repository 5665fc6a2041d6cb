"""The orchestrator's restart budget is a rate (3 in 60 s by default), a node past it marks the cell unhealthy, and
discovery stays on localhost unless widened explicitly. No ROS nodes: the supervised process is one that exits at
once (`python -m json.tool --ros-args ...` fails on its arguments)."""
from __future__ import annotations

import json
import time

import pytest

from m2s_ros.ros.orchestrator import ManagedNode, Orchestrator, cell_env


def _dying(orch: Orchestrator, tmp_path) -> ManagedNode:
    node = ManagedNode("assembly_executive", "json.tool", tmp_path / "dying.log")
    orch.nodes = [node]
    orch._spawn(node)
    return node


def _supervise(orch: Orchestrator, node: ManagedNode, until, timeout: float = 20.0) -> None:
    t_end = time.monotonic() + timeout
    while not until() and time.monotonic() < t_end:
        if node.proc is not None:
            node.proc.poll()
        orch.supervise_once()
        time.sleep(0.01)


def test_a_crash_loop_gives_up_and_marks_the_cell_unhealthy(tmp_path):
    orch = Orchestrator(nodes=["assembly_executive"], run_dir=tmp_path, max_restarts=3, backoff_s=0.01,
                        restart_window_s=60.0)
    node = _dying(orch, tmp_path)
    try:
        _supervise(orch, node, lambda: node.gave_up)
        assert node.gave_up and node.restarts == 3
        h = orch.health()
        assert h["healthy"] is False and h["gave_up"] == ["assembly_executive"]
        assert json.loads((tmp_path / "cell.json").read_text())["healthy"] is False
        assert orch.supervise_once() == []  # not restarted again
        events = [json.loads(line)["event"] for line in (tmp_path / "orchestrator.jsonl").read_text().splitlines()]
        assert events.count("restarted") == 3 and events[-1] == "gave_up"
    finally:
        orch.stop()


def test_restarts_spread_over_time_never_exhaust_the_budget(tmp_path):
    # each restart waits backoff_s (0.2 s) > window (0.1 s): no two restarts share a window, so the budget of 2
    # is never reached (the restart just before a quick death is inside the window: that alone is 1)
    orch = Orchestrator(nodes=["assembly_executive"], run_dir=tmp_path, max_restarts=2, backoff_s=0.2,
                        restart_window_s=0.1)
    node = _dying(orch, tmp_path)
    try:
        _supervise(orch, node, lambda: node.restarts >= 4 or node.gave_up)
        assert node.restarts >= 4 and not node.gave_up and orch.health()["healthy"]
    finally:
        orch.stop()


def test_discovery_is_localhost_unless_widened_explicitly(monkeypatch):
    env = cell_env(5, base={"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "5"
    assert cell_env(5, base={}, discovery_range="subnet")["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert cell_env(5, base={"M2S_DISCOVERY_RANGE": "SUBNET"})["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    with pytest.raises(ValueError):
        cell_env(5, base={}, discovery_range="everywhere")


def test_a_domain_stays_taken_while_any_node_of_its_cell_lives(tmp_path):
    """The lock is inherited by the nodes: a supervisor killed with its nodes left running still holds the domain,
    and a second cell is refused with the domain and the way out; the kernel frees it with the last node."""
    import subprocess
    import sys

    from m2s_ros.ros.orchestrator import DomainInUseError, DomainLock

    first = DomainLock(97, root=tmp_path)
    first.acquire()
    orphan = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], pass_fds=(first.fd,))
    first.release()  # the supervisor is gone; its node is not
    try:
        with pytest.raises(DomainInUseError, match="ROS domain 97 is in use"):
            DomainLock(97, root=tmp_path).acquire(wait_s=0.3)
    finally:
        orphan.kill()
        orphan.wait()
    again = DomainLock(97, root=tmp_path)
    again.acquire(wait_s=2.0)
    again.release()


def test_a_second_cell_in_a_taken_domain_starts_nothing(tmp_path):
    from m2s_ros.ros.orchestrator import DomainInUseError, DomainLock

    held = DomainLock(96)
    held.acquire()
    orch = Orchestrator(nodes=["assembly_executive"], run_dir=tmp_path, domain_id=96)
    orch.domain_wait_s = 0.3
    try:
        with pytest.raises(DomainInUseError):
            orch.start(timeout=5.0)
        assert all(n.proc is None for n in orch.nodes)
    finally:
        held.release()
        orch.stop()
