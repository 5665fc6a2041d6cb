"""Starts every node as its own process, waits for each to answer, restarts the dead, stops all in reverse.

ROS launch is not on PyPI, so this small supervisor stands in for it. Readiness is each node's
`/<node>/health` Trigger, asked from a private rclpy context in the cell's domain.

Restarts are budgeted as a rate: at most `max_restarts` in any `restart_window_s` (default 3 in 60 s), with
exponential backoff over the restarts in the window. A node that dies more often gives up: the cell is then
unhealthy, which the orchestrator logs as an error (so `m2s-cell up` prints it) and writes into `cell.json`
(`healthy`, `gave_up`) and `health.json` in the run folder.

Discovery stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) whatever the calling shell says; widening
it is explicit: `Orchestrator(discovery_range="SUBNET")` or the environment variable M2S_DISCOVERY_RANGE.

Standby processes (`standby=True`: `m2s-cell up` and the fault harness; off by default, since a short-lived cell, a
test's, an evaluation's or the main job's, would only pay their warm-up CPU on 2 cores): each live node gets one
spare process (m2s_ros.ros.standby) that
has loaded the node's module, the modules its start-up imports (WARM_MODULES) and its message types, but has not
called rclpy.init: it is not on the ROS graph. A restart hands the node to its spare instead of starting a new
interpreter (imports were 1.5-18 s of a restart on session 15's loaded 2-core machine); the restart budget, backoff
and cell health are the same either way, a spare is only a faster way to spawn. A new spare is started once the
node has run `standby_delay_s`, one warming at a time (a spare's imports cost a node start's CPU). A spare that
dies before going live is replaced only after its node's next restart (which starts a new interpreter): one that
cannot import does not loop.

A spare's memory is the cost (MB when warm, measured in session 15; RSS counts the shared libraries in full, USS is
its own pages): cell_sim 133 RSS / 78 USS, each arm driver 96 / 51, scene_perception 106 / 57, manual_planner
110 / 55, pose_estimator 325 / 202 (torch), motion_planner 180 / 86, assembly_executive 146 / 81; the whole cell's
8 spares 1.19 GB RSS, 0.71 GB PSS, 0.66 GB USS. Each event `standby_warm` logs its RSS.
"""
from __future__ import annotations

import json
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger

from m2s_ros.core.cell_config import REPO_ROOT, default_config_path
from m2s_ros.ros.graph_cache import GraphCacheWriter

log = logging.getLogger("m2s_ros.orchestrator")

# node name -> module that runs it; order = start order (stop is the reverse)
NODE_MODULES: dict[str, str] = {
    "cell_sim": "m2s_ros.nodes.cell_sim",
    "left_arm_driver": "m2s_ros.nodes.arm_driver",
    "right_arm_driver": "m2s_ros.nodes.arm_driver",
    "scene_perception": "m2s_ros.nodes.scene_perception",
    "manual_planner": "m2s_ros.nodes.manual_planner",
    "pose_estimator": "m2s_ros.nodes.pose_estimator",
    "motion_planner": "m2s_ros.nodes.motion_planner",
    "assembly_executive": "m2s_ros.nodes.assembly_executive",
}
DEFAULT_NODES = list(NODE_MODULES)

# node module -> modules its start-up imports inside functions (a standby imports them too); found by diffing
# sys.modules between a node's import and its executor's spin
WARM_MODULES: dict[str, tuple[str, ...]] = {
    "m2s_ros.nodes.cell_sim": ("m2s_ros.core.sim.persist", "m2s_ros.core.sim.render"),
    "m2s_ros.nodes.scene_perception": ("m2s_ros.core.perception.fixtures",),
    "m2s_ros.nodes.motion_planner": ("m2s_ros.core.mesh",),  # trimesh, scipy
}


class NodeStartError(RuntimeError):
    """A node that did not come up; the message holds its last log lines."""


class DomainInUseError(NodeStartError):
    """Another cell of this checkout (or nodes it left behind) runs in the same ROS domain."""


class DomainLock:
    """One cell a domain, per checkout: an exclusive flock on runs/.domains/<id>.lock that every node inherits, so
    it is held while any node of the cell lives, orphans left by a killed supervisor included, and the kernel drops
    it when the last one dies (kill -9 too). Two cells in one domain see each other's services and topics: the
    second would corrupt the first's job."""

    def __init__(self, domain_id: int, root: Path | None = None):
        self.path = (root or REPO_ROOT / "runs" / ".domains") / f"{int(domain_id)}.lock"
        self.domain_id = int(domain_id)
        self.fd: int | None = None

    def acquire(self, wait_s: float = 10.0) -> None:
        """Take the lock, waiting up to `wait_s` for a cell that is stopping; DomainInUseError otherwise."""
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
                    os.close(fd)
                    raise DomainInUseError(
                        f"ROS domain {self.domain_id} is in use by another cell of this checkout ({holder or 'pid ?'}; "
                        f"its nodes hold {self.path}): stop it (check `ps -eo pid,cmd | grep m2s_ros.nodes`) or "
                        "choose another domain (--domain-id / ROS_DOMAIN_ID)") from None
                time.sleep(0.2)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"orchestrator pid {os.getpid()} since {time.strftime('%H:%M:%S')}".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        """Our own hold; the nodes' copies go when they exit."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


@dataclass
class Standby:
    """A node's spare process, warming or warm; `spec` is what the node would be started with (module, arguments,
    environment): a spare goes live only for the same."""

    proc: subprocess.Popen
    spec: tuple
    warm_s: float | None = None
    rss_kb: int | None = None

    def read_warm(self) -> bool:
        """True once it said it is warm (read without blocking)."""
        if self.warm_s is None and self.proc.stdout is not None \
                and select.select([self.proc.stdout], [], [], 0)[0]:
            words = self.proc.stdout.readline().split()
            if len(words) == 3 and words[0] == b"warm":
                self.warm_s, self.rss_kb = float(words[1]), int(words[2])
        return self.warm_s is not None

    def go(self) -> bool:
        """Make it the node; False when it is gone already."""
        self.proc.stdout.close()
        try:
            self.proc.stdin.write(b"go\n")
            self.proc.stdin.close()
        except (OSError, ValueError):  # it died: the pipe has no reader
            return False
        return self.proc.poll() is None

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()
        for pipe in (self.proc.stdin, self.proc.stdout):
            try:
                pipe.close()
            except OSError:  # a write end whose reader is gone
                pass


@dataclass
class ManagedNode:
    name: str
    module: str
    log_path: Path
    extra_args: list[str] = field(default_factory=list)
    proc: subprocess.Popen | None = None
    restarts: int = 0
    next_restart: float = 0.0
    log_file: object = None
    restart_times: deque = field(default_factory=deque)  # monotonic times of the restarts inside the window
    gave_up: bool = False
    standby: Standby | None = None
    standby_failed: bool = False  # a spare died before going live: none again until the node restarts
    started_at: float = 0.0  # monotonic time of the last spawn

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def tail(self, n: int = 20) -> str:
        try:
            with open(self.log_path, errors="replace") as f:
                return "".join(deque(f, maxlen=n))
        except OSError:
            return "(no log)"


DISCOVERY_RANGES = ("LOCALHOST", "SUBNET", "SYSTEM_DEFAULT", "OFF")


def cell_env(domain_id: int | None, base: dict[str, str] | None = None,
             discovery_range: str | None = None) -> dict[str, str]:
    """Environment for the cell's processes: the domain, and discovery on this host only unless widened explicitly
    (`discovery_range`, else M2S_DISCOVERY_RANGE; an inherited ROS_AUTOMATIC_DISCOVERY_RANGE does not widen it)."""
    env = dict(os.environ if base is None else base)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    rng = (discovery_range or env.get("M2S_DISCOVERY_RANGE") or "LOCALHOST").upper()
    if rng not in DISCOVERY_RANGES:
        raise ValueError(f"discovery range {rng!r} is not one of {', '.join(DISCOVERY_RANGES)}")
    if rng != "LOCALHOST":
        log.warning("discovery widened to %s: nodes on other hosts can reach this cell", rng)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = rng
    env["PYTHONUNBUFFERED"] = "1"
    return env


def new_run_dir(root: Path | None = None, prefix: str = "cell") -> Path:
    root = root or (REPO_ROOT / "runs")
    d = root / f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    d.mkdir(parents=True, exist_ok=True)
    return d


class Orchestrator:
    """Process supervisor for a set of nodes in one ROS domain."""

    def __init__(
        self,
        nodes: list[str] | None = None,
        config: str | Path | None = None,
        domain_id: int | None = None,
        run_dir: Path | None = None,
        max_restarts: int = 3,
        backoff_s: float = 1.0,
        node_args: dict[str, list[str]] | None = None,
        restart_window_s: float = 60.0,
        discovery_range: str | None = None,
        graph_cache: Path | None = None,
        standby: bool = False,
        standby_delay_s: float = 5.0,
    ):
        names = nodes or DEFAULT_NODES
        unknown = [n for n in names if n not in NODE_MODULES]
        if unknown:
            raise ValueError(f"unknown node(s) {unknown}; known: {', '.join(NODE_MODULES)}")
        self.config = Path(config) if config else default_config_path()
        if not self.config.exists():
            raise FileNotFoundError(f"config {self.config} not found")
        self.domain_id = domain_id if domain_id is not None else int(os.environ.get("ROS_DOMAIN_ID", "0"))
        self.run_dir = run_dir or new_run_dir()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.max_restarts = max_restarts
        self.restart_window_s = float(restart_window_s)
        self.backoff_s = backoff_s
        self.standby = standby
        self.standby_delay_s = float(standby_delay_s)
        self.warm_modules = dict(WARM_MODULES)
        node_args = node_args or {}
        self.nodes = [
            ManagedNode(n, NODE_MODULES[n], self.run_dir / f"{n}.log", node_args.get(n, [])) for n in names
        ]
        self.env = cell_env(self.domain_id, discovery_range=discovery_range)
        self.env["M2S_CELL_RUN_DIR"] = str(self.run_dir)  # where restarted nodes find their run-time state
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._domain_lock = DomainLock(self.domain_id)
        self.domain_wait_s = 10.0  # for a cell of this checkout that is still stopping in the domain
        self._events = open(self.run_dir / "orchestrator.jsonl", "a")
        self._ctx: Context | None = None
        self._probe = None
        self._health_clients: dict[str, object] = {}  # node name -> its /<name>/health client
        # the graph the long-lived probe sees, for `m2s ... list` (ros2cli's daemon); written while run() supervises
        self._graph_cache = GraphCacheWriter(graph_cache, {f"/{n.name}" for n in self.nodes}) if graph_cache else None

    # -- events -----------------------------------------------------------------------------------------------
    def _event(self, kind: str, **fields: object) -> None:
        rec = {"t": time.time(), "event": kind, **fields}
        self._events.write(json.dumps(rec) + "\n")
        self._events.flush()
        log.info("%s %s", kind, " ".join(f"{k}={v}" for k, v in fields.items()))

    # -- processes --------------------------------------------------------------------------------------------
    def _node_args(self, node: ManagedNode) -> list[str]:
        return [
            "--ros-args",
            "-r", f"__node:={node.name}",
            "--params-file", str(self.config),  # parsed once, by rcl: the node reads its values from its parameters
            *node.extra_args,
        ]

    def _popen(self, cmd: list[str], **kwargs: object) -> subprocess.Popen:
        return subprocess.Popen(
            cmd, env=self.env, cwd=str(REPO_ROOT),
            start_new_session=True,  # Ctrl-C in the terminal reaches the orchestrator only; it stops nodes in order
            pass_fds=(self._domain_lock.fd,) if self._domain_lock.fd is not None else (),  # held while it lives
            **kwargs)

    def _spawn(self, node: ManagedNode) -> None:
        """Start the node: its warm spare goes live when it has one started for the same command, else a new
        process."""
        args = self._node_args(node)
        spare = self._take_standby(node, (node.module, tuple(args), dict(self.env)))
        if node.log_file:
            node.log_file.close()
        node.log_file = open(node.log_path, "a")
        node.log_file.write(f"--- start {time.strftime('%H:%M:%S')} (restart {node.restarts}"
                            + (f", standby pid {spare.proc.pid}" if spare else "") + ") ---\n")
        node.log_file.flush()
        if spare is not None and spare.go():
            node.proc = spare.proc
        else:
            if spare is not None:  # it died between the last check and now
                self._event("standby_lost", node=node.name, pid=spare.proc.pid, code=spare.proc.poll())
                node.log_file.write(f"--- standby pid {spare.proc.pid} was gone: a new process ---\n")
                node.log_file.flush()
                spare.kill()
                spare = None
            node.proc = self._popen([sys.executable, "-m", node.module, *args], stdout=node.log_file,
                                    stderr=subprocess.STDOUT)
            node.standby_failed = False  # a spare is tried again (once) for the new process
        node.started_at = time.monotonic()
        self._event("spawn", node=node.name, pid=node.proc.pid, standby=spare is not None)

    # -- standby processes ------------------------------------------------------------------------------------
    def _take_standby(self, node: ManagedNode, spec: tuple) -> Standby | None:
        spare, node.standby = node.standby, None
        if spare is None:
            return None
        if spare.proc.poll() is None and spare.spec == spec:
            return spare
        self._event("standby_dropped", node=node.name, pid=spare.proc.pid, code=spare.proc.poll(),
                    why="died" if spare.proc.poll() is not None else "started with other arguments or environment")
        spare.kill()
        return None

    def _start_standby(self, node: ManagedNode) -> None:
        args = self._node_args(node)
        cmd = [sys.executable, "-m", "m2s_ros.ros.standby", "--log", str(node.log_path),
               *(f"--warm={m}" for m in self.warm_modules.get(node.module, ())), node.module, *args]
        with open(self.run_dir / f"{node.name}.standby.log", "a") as err:
            err.write(f"--- standby {time.strftime('%H:%M:%S')} ---\n")
            err.flush()
            proc = self._popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)
        node.standby = Standby(proc, (node.module, tuple(args), dict(self.env)))
        self._event("standby", node=node.name, pid=proc.pid)

    def _drop_standby(self, node: ManagedNode) -> None:
        if node.standby is not None:
            node.standby.kill()
            node.standby = None

    def _tend_standbys(self) -> None:
        """Note spares that got warm or died; start a missing one, one warming at a time (the caller holds the
        lock)."""
        warming = False
        for n in self.nodes:
            sb = n.standby
            if sb is None:
                continue
            if sb.proc.poll() is not None:
                n.standby, n.standby_failed = None, True
                sb.kill()
                self._event("standby_died", node=n.name, pid=sb.proc.pid, code=sb.proc.returncode)
                log.warning("the standby process of %s exited (%s) before it was needed: its next restart starts "
                            "a new process (see %s)", n.name, sb.proc.returncode,
                            self.run_dir / f"{n.name}.standby.log")
            elif sb.warm_s is None:
                if sb.read_warm():
                    self._event("standby_warm", node=n.name, pid=sb.proc.pid, seconds=sb.warm_s,
                                rss_mb=round(sb.rss_kb / 1024))
                else:
                    warming = True
        if warming or not self.standby:
            return
        now = time.monotonic()
        for n in self.nodes:
            if n.standby is None and not n.standby_failed and not n.gave_up and n.alive() \
                    and now - n.started_at >= self.standby_delay_s:
                self._start_standby(n)
                return

    def standby_settled(self) -> bool:
        """True when every live node that can have a spare has a warm one (always, with standby off)."""
        with self._lock:
            return all(n.standby is not None and n.standby.warm_s is not None
                       for n in self.nodes if self.standby and not n.standby_failed and not n.gave_up)

    def _probe_node(self):
        if self._probe is None:
            self._ctx = Context()
            # no rclpy signal handlers: Ctrl-C/SIGTERM belong to the supervisor, which stops nodes in order
            rclpy.init(context=self._ctx, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
            self._probe = rclpy.create_node("m2s_orchestrator_probe", context=self._ctx)
            self._exec = SingleThreadedExecutor(context=self._ctx)
            self._exec.add_node(self._probe)
        return self._probe

    def is_ready(self, name: str, timeout: float = 1.0) -> bool:
        """True when /<name>/health answers success."""
        node = self._probe_node()
        # one client a node, kept: a restarted node's new server is matched to it as soon as discovery sees it,
        # where a client made for each ask had to be matched anew every time
        client = self._health_clients.get(name)
        if client is None:
            client = self._health_clients[name] = node.create_client(Trigger, f"/{name}/health")
        if not client.wait_for_service(timeout_sec=timeout):
            return False
        future = client.call_async(Trigger.Request())
        self._exec.spin_until_future_complete(future, timeout_sec=timeout)
        if not future.done():
            client.remove_pending_request(future)  # asked of a dead server, or of one not matched yet
            return False
        return bool(future.result() is not None and future.result().success)

    def start(self, timeout: float = 90.0) -> None:
        """Start all nodes, then wait until each answers; raise NodeStartError with the log tail otherwise, and
        DomainInUseError, before anything starts, when another cell of this checkout runs in the domain."""
        self._domain_lock.acquire(self.domain_wait_s)
        for n in self.nodes:
            self._spawn(n)
        deadline = time.monotonic() + timeout
        pending = [n for n in self.nodes]
        while pending:
            for n in list(pending):
                if not n.alive():
                    self.stop()
                    raise NodeStartError(f"node {n.name} exited with code {n.proc.returncode} while starting; "
                                         f"last log lines ({n.log_path}):\n{n.tail()}")
                if self.is_ready(n.name, timeout=0.5):
                    pending.remove(n)
                    self._event("ready", node=n.name, pid=n.pid)
            if pending and time.monotonic() > deadline:
                names = ", ".join(n.name for n in pending)
                tails = "\n".join(f"[{n.name}]\n{n.tail()}" for n in pending)
                self.stop()
                raise NodeStartError(f"node(s) {names} did not answer within {timeout:.0f} s:\n{tails}")
        self._write_cell_json()

    # -- health -----------------------------------------------------------------------------------------------
    def health(self) -> dict[str, object]:
        """The cell's health: unhealthy once a node gave up (or is dead and not being restarted)."""
        gave_up = [n.name for n in self.nodes if n.gave_up]
        nodes = {n.name: {"alive": n.alive(), "pid": n.pid, "restarts": n.restarts, "gave_up": n.gave_up,
                          "standby_pid": sb.proc.pid if (sb := n.standby) else None}
                 for n in self.nodes}
        return {"healthy": not gave_up, "gave_up": gave_up, "nodes": nodes,
                "restart_budget": {"max_restarts": self.max_restarts, "window_s": self.restart_window_s}}

    def _write_cell_json(self) -> None:
        h = self.health()
        (self.run_dir / "cell.json").write_text(json.dumps(
            {"pid": os.getpid(), "domain_id": self.domain_id, "config": str(self.config),
             "nodes": {n.name: n.pid for n in self.nodes}, "healthy": h["healthy"], "gave_up": h["gave_up"]},
            indent=2))
        (self.run_dir / "health.json").write_text(json.dumps({"t": time.time(), **h}, indent=2))

    def supervise_once(self) -> list[str]:
        """Restart dead nodes: at most max_restarts in any restart_window_s, with exponential backoff over the
        restarts in the window; a node past that gives up and the cell is unhealthy. Then tend the standby
        processes. Returns the names restarted now."""
        restarted = []
        if self._stopping.is_set():
            return restarted
        with self._lock:
            now = time.monotonic()
            for n in self.nodes:
                if n.alive() or n.proc is None or n.gave_up:
                    continue
                if n.next_restart == 0.0:
                    while n.restart_times and now - n.restart_times[0] > self.restart_window_s:
                        n.restart_times.popleft()  # restarts older than the window no longer count
                    recent = len(n.restart_times)
                    if recent >= self.max_restarts:
                        n.gave_up = True
                        self._drop_standby(n)
                        self._event("gave_up", node=n.name, code=n.proc.returncode, restarts=n.restarts,
                                    window_s=self.restart_window_s)
                        log.error("cell unhealthy: %s died %d times within %.0f s and is not restarted again "
                                  "(last log lines in %s)", n.name, recent + 1, self.restart_window_s, n.log_path)
                        self._write_cell_json()
                        continue
                    delay = self.backoff_s * (2 ** recent)
                    n.next_restart = now + delay
                    self._event("died", node=n.name, code=n.proc.returncode, restart_in_s=round(delay, 2))
                    self._write_cell_json()  # a caller waiting on it learns its request is lost
                elif now >= n.next_restart:
                    n.restarts += 1
                    n.restart_times.append(now)
                    n.next_restart = 0.0
                    self._spawn(n)
                    self._event("restarted", node=n.name, pid=n.pid, restarts=n.restarts)
                    self._write_cell_json()
                    restarted.append(n.name)
            self._tend_standbys()
        return restarted

    def settle_graph_cache(self, timeout_s: float = 15.0, poll_s: float = 0.1) -> bool:
        """Keep the graph cache until it holds the whole cell (so listings are complete once the cell says ready);
        False when it did not within `timeout_s` (listings then discover for themselves)."""
        if self._graph_cache is None:
            return False
        deadline = time.monotonic() + timeout_s
        probe = self._probe_node()
        while time.monotonic() < deadline:
            self._exec.spin_once(timeout_sec=poll_s)
            if self._graph_cache.update(probe):
                return True
        return False

    def run(self, poll_s: float = 0.2) -> None:
        """Supervise until stop() is called (from a signal handler or another thread)."""
        while not self._stopping.wait(poll_s):
            self.supervise_once()
            if self._graph_cache is not None:
                try:
                    self._graph_cache.update(self._probe_node())
                except Exception as e:  # noqa: BLE001 - the cache is a convenience; supervision goes on
                    log.warning("graph cache not written: %s: %s", type(e).__name__, e)

    def stop(self, grace_s: float = 4.0) -> None:
        """Kill the standby processes, then stop every node in reverse start order: SIGINT, then SIGTERM, then
        SIGKILL."""
        if self._stopping.is_set() and all(not n.alive() and n.standby is None for n in self.nodes):
            return
        self._stopping.set()
        with self._lock:
            for n in self.nodes:
                self._drop_standby(n)
            for n in reversed(self.nodes):
                if n.alive():
                    n.proc.send_signal(signal.SIGINT)
                    try:
                        n.proc.wait(timeout=grace_s)
                    except subprocess.TimeoutExpired:
                        n.proc.terminate()
                        try:
                            n.proc.wait(timeout=1.0)
                        except subprocess.TimeoutExpired:
                            n.proc.kill()
                            n.proc.wait()
                    self._event("stopped", node=n.name, code=n.proc.returncode)
                if n.log_file:
                    n.log_file.close()
        self._domain_lock.release()
        if self._graph_cache is not None:
            self._graph_cache.remove()
        if self._probe is not None:
            self._probe.destroy_node()
            rclpy.shutdown(context=self._ctx)
            self._probe = None
            self._health_clients.clear()
        self._events.close() if not self._events.closed else None

    def node(self, name: str) -> ManagedNode:
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(name)
