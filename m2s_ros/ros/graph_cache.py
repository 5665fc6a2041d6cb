"""The cell's graph cache, which ros2cli keeps in its daemon: `m2s-cell up`'s long-lived probe node sees the whole
ROS graph, and the orchestrator writes what it sees to `runs/cell-domain<N>.graph.json`. A fresh `m2s ... list`
process then answers from that file at once instead of waiting seconds for its own discovery to settle.

No rclpy at import: the CLI reads the cache without starting ROS.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RUNS_DIR = Path(__file__).resolve().parents[2] / "runs"
HIDDEN_NODE_PREFIXES = ("m2s_cli_", "m2s_orchestrator_probe", "_")
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"  # rmw's name for an endpoint whose node is not known yet
NODE_SERVICES = ("get_parameters", "list_parameters", "health")  # /<node>/<these> imply that node exists
CACHE_STABLE_S = 0.5  # a view is complete only after it held this long (a node coming up adds endpoints in bursts)
CACHE_MAX_AGE_S = 5.0  # the orchestrator rewrites the file at least every second; older means it is stuck or gone


def cell_pid_file(domain_id: int) -> Path:
    """The pid file of the `m2s-cell up` running in `domain_id`."""
    return RUNS_DIR / f"cell-domain{domain_id}.pid"


def graph_cache_file(domain_id: int) -> Path:
    """The graph cache that `m2s-cell up` keeps for `domain_id`."""
    return RUNS_DIR / f"cell-domain{domain_id}.graph.json"


def is_hidden_node(name: str) -> bool:
    """True for the tool's own nodes and the orchestrator probe (a bare node name, no namespace)."""
    return name.startswith(HIDDEN_NODE_PREFIXES)


def _hidden_path(name: str) -> bool:
    """True for a service or topic under a hidden node's private namespace (/m2s_cli_123/get_parameters, ...)."""
    parts = name.strip("/").split("/")
    return len(parts) > 1 and is_hidden_node(parts[0])


@dataclass(frozen=True)
class GraphView:
    """What can be said about the graph at one moment (hidden nodes left out unless asked)."""

    nodes: frozenset[str]
    topics: frozenset[tuple[str, tuple[str, ...]]]
    services: frozenset[tuple[str, tuple[str, ...]]]
    settled: bool  # every endpoint has a known node and every node-named service has its node

    def complete(self, roster: frozenset[str] | set[str] | None) -> bool:
        """Settled, and every node of `roster` is there with its /health service."""
        services = {name for name, _ in self.services}
        return self.settled and (roster is None or all(r in self.nodes and f"{r}/health" in services
                                                       for r in roster))

    def to_json(self) -> dict[str, Any]:
        return {"nodes": sorted(self.nodes), "topics": [[n, list(t)] for n, t in sorted(self.topics)],
                "services": [[n, list(t)] for n, t in sorted(self.services)], "settled": self.settled}

    @staticmethod
    def from_json(d: dict[str, Any]) -> GraphView:
        return GraphView(frozenset(d["nodes"]), frozenset((n, tuple(t)) for n, t in d["topics"]),
                         frozenset((n, tuple(t)) for n, t in d["services"]), bool(d["settled"]))


def graph_view(node: Any, show_all: bool = False) -> GraphView:
    """The graph as `node`'s rmw cache holds it now; `node` itself is never listed."""
    me = node.get_name()
    settled = True
    nodes: set[str] = set()
    for name, ns in node.get_node_names_and_namespaces():
        if name == me or (is_hidden_node(name) and not show_all):
            continue
        nodes.add(f"{ns.rstrip('/')}/{name}")
        try:  # every node publishes /rosout: a node without a known publisher is not fully discovered yet
            settled &= bool(node.get_publisher_names_and_types_by_node(name, ns))
        except Exception:  # noqa: BLE001 - the node left between the two calls
            settled = False
    topics = set()
    for name, types in node.get_topic_names_and_types():
        infos = node.get_publishers_info_by_topic(name) + node.get_subscriptions_info_by_topic(name)
        if any(i.node_name == UNKNOWN_NODE for i in infos):
            settled = False  # the endpoint is known, its node (ros_discovery_info) not yet
        owners = [i.node_name for i in infos if i.node_name != UNKNOWN_NODE]
        if show_all or not owners or any(o != me and not is_hidden_node(o) for o in owners):
            topics.add((name, tuple(types)))
    services = set()
    for name, types in node.get_service_names_and_types():
        if not show_all and (_hidden_path(name) or name.startswith(f"/{me}/")):
            continue
        services.add((name, tuple(types)))
        owner, _, leaf = name.rpartition("/")
        if leaf in NODE_SERVICES and owner and owner not in nodes:
            settled = False  # a node's own service arrived before the node's entry
    return GraphView(frozenset(nodes), frozenset(topics), frozenset(services), settled)


class GraphCacheWriter:
    """Kept by the orchestrator: `update()` on every supervision tick writes the probe's view when it changed, and
    at least every second (the reader's sign that the cell is alive)."""

    def __init__(self, path: Path, roster: set[str]):
        self.path = path
        self.roster = frozenset(roster)
        self._last: tuple[GraphView, GraphView] | None = None
        self._same_since = 0.0
        self._written = (0.0, False)  # (monotonic time, complete) of the last write

    def update(self, node: Any) -> bool:
        """Write the view if it changed (or a second passed); True when the cache is complete."""
        views = (graph_view(node, show_all=False), graph_view(node, show_all=True))
        now = time.monotonic()
        changed = views != self._last
        if changed:
            self._last, self._same_since = views, now
        complete = views[0].complete(self.roster) and now - self._same_since >= CACHE_STABLE_S
        if changed or complete != self._written[1] or now - self._written[0] >= 1.0:
            self._write(views, complete, node.get_name())
            self._written = (now, complete)
        return complete

    def _write(self, views: tuple[GraphView, GraphView], complete: bool, me: str) -> None:
        shown, every = views
        every_json = every.to_json()
        every_json["nodes"] = sorted(set(every_json["nodes"]) | {f"/{me}"})  # `--all` shows the probe itself
        doc = {"pid": os.getpid(), "time": time.time(), "roster": sorted(self.roster), "complete": complete,
               "view": shown.to_json(), "all": every_json}
        tmp = self.path.with_suffix(".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, self.path)  # a reader sees the old file or the new one, never half of one

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def read_graph_cache(domain_id: int, show_all: bool = False) -> GraphView | None:
    """The cell's graph from the cache of the `m2s-cell up` running in `domain_id`, or None when there is none, it
    is stale, or the graph was not complete and stable when it was written (the caller then discovers itself)."""
    try:
        pid = int(cell_pid_file(domain_id).read_text())
        doc = json.loads(graph_cache_file(domain_id).read_text())
        os.kill(pid, 0)  # the orchestrator is alive
    except (OSError, ValueError):
        return None
    if doc.get("pid") != pid or not doc.get("complete") or abs(time.time() - float(doc.get("time", 0))) > \
            CACHE_MAX_AGE_S:
        return None
    try:
        return GraphView.from_json(doc["all" if show_all else "view"])
    except (KeyError, TypeError, ValueError):
        return None
