"""`m2s` and `m2s-cell` command lines against a running cell_sim (its own ROS domain)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from m2s_ros.ros.testing import running_cell

pytestmark = pytest.mark.integration
DOMAIN = 63


def _m2s(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = {**os.environ, "ROS_DOMAIN_ID": str(DOMAIN), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    return subprocess.run([sys.executable, "-m", "m2s_ros.cli.ros_tool", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_cell_up_and_down(tmp_path):
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    up = subprocess.Popen([sys.executable, "-m", "m2s_ros.cli.cell", "up", "--nodes", "cell_sim",
                           "--domain-id", str(DOMAIN), "--run-dir", str(tmp_path)],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = []
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        line = up.stdout.readline()
        lines.append(line)
        if "all nodes up" in line or up.poll() is not None:
            break
    assert any("cell_sim" in l and "pid" in l for l in lines), lines
    # with the cell's roster (its pid file) every listing is complete at once, and the same each time; the
    # orchestrator's probe and the tool's own node are not in it
    from m2s_ros.cli.ros_tool import cell_roster

    assert cell_roster(DOMAIN) == {"/cell_sim"}
    listing = _m2s("node", "list")
    assert listing.stdout == "/cell_sim\n", listing.stdout + listing.stderr
    services = [_m2s("service", "list").stdout for _ in range(2)]
    assert services[0] == services[1] and "/sim/spawn" in services[0] and "/cell_sim/health" in services[0]
    assert "m2s_cli_" not in services[0] and "m2s_orchestrator_probe" not in services[0]
    # the answers came from the cell's graph cache (its probe's view), and agree with a discovery of our own
    from m2s_ros.ros.graph_cache import graph_cache_file, read_graph_cache

    cached = read_graph_cache(DOMAIN)
    assert cached is not None and cached.nodes == {"/cell_sim"}
    assert services[0].split() == sorted(name for name, _ in cached.services)
    own = subprocess.run([sys.executable, "-c", "import sys, m2s_ros.cli.ros_tool as t; "
                          "t.read_graph_cache = lambda *a, **k: None; sys.exit(t.main(['service', 'list']))"],
                         capture_output=True, text=True, timeout=60, env={**env, "ROS_DOMAIN_ID": str(DOMAIN)})
    assert own.stdout == services[0], own.stderr
    down = subprocess.run([sys.executable, "-m", "m2s_ros.cli.cell", "down", "--domain-id", str(DOMAIN)],
                          capture_output=True, text=True, timeout=30, env=env)
    if down.returncode != 0:
        up.kill()
    out = up.communicate(timeout=20)[0]
    assert down.returncode == 0, down.stderr + out
    assert up.returncode == 0, out
    assert (tmp_path / "cell_sim.log").exists()
    assert not graph_cache_file(DOMAIN).exists()  # a stopped cell leaves no cache to be trusted


# before the module's `sim` cell comes up: a second cell beside the demo's nine nodes slows its start on 2 cores
def test_a_terminated_demo_stops_its_nodes(tmp_path):
    """SIGTERM to `m2s-cell demo` (as `timeout` sends it) stops every node it started: none is left running."""
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(DOMAIN + 1)}
    demo = subprocess.Popen([sys.executable, "-m", "m2s_ros.cli.cell", "demo", "--domain-id", str(DOMAIN + 1)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: list[str] = []
    up = threading.Event()

    def read() -> None:  # a reader thread: a blocking readline would outlast any deadline
        for line in demo.stdout:
            lines.append(line)
            if "cell up" in line:
                up.set()

    threading.Thread(target=read, daemon=True).start()
    # longer than the orchestrator's own 120 s start timeout, so that a node that never came up is named below
    deadline = time.monotonic() + 200
    while not up.is_set() and demo.poll() is None and time.monotonic() < deadline:
        up.wait(0.5)
    if not up.is_set():
        demo.kill()
        demo.wait(timeout=30)
    assert up.is_set(), "the demo's cell did not come up:\n" + "".join(lines[-40:])
    logs = next(ln for ln in lines if "cell up" in ln).split("logs: ")[-1].rstrip(")\n")
    from pathlib import Path

    pids = json.loads((Path(logs) / "cell.json").read_text())["nodes"].values()
    demo.send_signal(signal.SIGTERM)
    assert demo.wait(timeout=60) == 130, "".join(lines[-40:])
    time.sleep(1.0)
    alive = [p for p in pids if Path(f"/proc/{p}").exists() and "zombie" not in Path(f"/proc/{p}/status").read_text()]
    assert not alive, f"nodes left running: {alive}"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    with running_cell(nodes=["cell_sim"], domain_id=DOMAIN, run_dir=tmp_path_factory.mktemp("toolrun")) as c:
        yield c


def _listing(*args: str, expect: str, tries: int = 5) -> str:
    """The CLI's listing, asked again while `expect` is missing: discovery in a fresh process is asynchronous."""
    out = ""
    for _ in range(tries):
        r = _m2s(*args)
        assert r.returncode == 0, r.stderr
        out = r.stdout
        if expect in out:
            break
    return out


def test_topic_service_node_lists(sim):
    assert "/camera/color/image_raw [sensor_msgs/msg/Image]" in _listing("topic", "list", "-t",
                                                                          expect="/camera/color/image_raw")
    services = _listing("service", "list", expect="/cell_sim/health")
    assert "/sim/spawn" in services and "/cell_sim/health" in services
    assert "/cell_sim" in _listing("node", "list", expect="/cell_sim")


def test_echo_once_pretty_prints_json_payloads(sim):
    r = _m2s("topic", "echo", "/sim/part_poses", "--once", "--timeout", "20")
    assert r.returncode == 0, r.stderr
    first = r.stdout.split("---")[0]
    assert json.loads(first)["schema"] == "sim_part_poses"


def test_hz_measures_the_camera_rate(sim):
    r = _m2s("topic", "hz", "/camera/color/camera_info", "--duration", "4", "--json")
    assert r.returncode == 0, r.stderr
    rate = json.loads(r.stdout.strip().splitlines()[-1])["rate_hz"]
    assert 0.5 < rate < 20


def test_service_call_json_and_trigger(sim):
    r = _m2s("service", "call", "/sim/status", "{}")
    assert r.returncode == 0 and json.loads(r.stdout)["ok"] is True
    bad = _m2s("service", "call", "/sim/status", "[1,")
    assert bad.returncode == 1 and "bad_request" in bad.stdout
    r = _m2s("service", "call", "/cell_sim/health")
    assert r.returncode == 0 and json.loads(r.stdout)["success"] is True


def test_param_get_and_set(sim):
    r = _m2s("param", "get", "cell_sim", "physics_hz")
    assert r.returncode == 0 and float(r.stdout) == 240.0
    assert _m2s("param", "get", "cell_sim", "no_such_param").returncode == 1


def test_listings_hide_the_tools_own_nodes(sim):
    nodes = _listing("node", "list", expect="/cell_sim")
    services = _listing("service", "list", expect="/cell_sim/health")
    for out in (nodes, services):
        assert "m2s_cli_" not in out and "m2s_orchestrator_probe" not in out
    assert "/m2s_orchestrator_probe" in _listing("node", "list", "--all", expect="/m2s_orchestrator_probe").split()


def test_param_list_and_describe(sim):
    r = _m2s("param", "list", "cell_sim")
    assert r.returncode == 0 and "physics_hz" in r.stdout.split(), r.stderr
    r = _m2s("param", "describe", "cell_sim", "physics_hz", "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["name"] == "physics_hz" and info["value"] == 240.0 and info["type"] == "double"
    assert _m2s("param", "describe", "cell_sim", "no_such_param").returncode == 1
