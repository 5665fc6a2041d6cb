"""`m2s`: the ros2cli habits that PyPI lacks (topic list|echo|hz, service list|call, node list, param ...).

`param` does get|set|list|describe.

Like ros2cli it honours ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE from the environment.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from m2s_ros.ros.graph_cache import GraphView, cell_pid_file, graph_view, read_graph_cache

# A cell from `m2s-cell up` keeps a graph cache (ros2cli keeps one in its daemon): listings answer from it at once.
# Without one (or while it is incomplete) a fresh process waits until discovery settles, i.e.
# consecutive answers agree for STABLE_S after at least DISCOVERY_WAIT_S. When `m2s-cell up` runs the cell in this
# domain its roster says which nodes must be there, so the wait ends once they and their services are (ROSTER_*).
DISCOVERY_WAIT_S = 2.0   # without a roster: at least this long before an answer counts ...
STABLE_S = 1.0           # ... and the same answer for this long (consecutive polls)
ROSTER_WAIT_S = 0.4
ROSTER_STABLE_S = 0.5
POLL_S = 0.1
MAX_DISCOVERY_S = 12.0   # give up waiting and answer with what is known


def cell_roster(domain_id: int) -> frozenset[str] | None:
    """The nodes that `m2s-cell up` runs in `domain_id` (its pid file, its children's `__node:=` arguments), or None."""
    try:
        pid = int(cell_pid_file(domain_id).read_text())
        children = " ".join(f.read_text() for f in Path(f"/proc/{pid}/task").glob("*/children")).split()
    except (OSError, ValueError):
        return None  # no cell started by `m2s-cell up` here (or not Linux): fall back to waiting for stability
    names = set()
    for child in children:
        try:
            args = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        names |= {"/" + a[len(b"__node:="):].decode() for a in args if a.startswith(b"__node:=")}
    return frozenset(names) or None


def msg_to_dict(msg: Any, max_array: int = 16) -> Any:
    """A ROS message as plain data; long arrays are summarised, JSON-in-String payloads parsed."""
    if hasattr(msg, "get_fields_and_field_types"):
        out = {}
        for field in msg.get_fields_and_field_types():
            out[field] = msg_to_dict(getattr(msg, field), max_array)
        if set(out) == {"data"} and isinstance(out["data"], str):
            try:
                return json.loads(out["data"])
            except json.JSONDecodeError:
                return out
        return out
    if isinstance(msg, (bytes, bytearray)) or (hasattr(msg, "__len__") and hasattr(msg, "tolist") and not isinstance(msg, str)):
        seq = list(msg) if not hasattr(msg, "tolist") else msg.tolist()
        if len(seq) > max_array:
            return f"<{len(seq)} values>"
        return [msg_to_dict(v, max_array) for v in seq]
    if isinstance(msg, (list, tuple)):
        if len(msg) > max_array and not hasattr(msg[0] if msg else None, "get_fields_and_field_types"):
            return f"<{len(msg)} values>"
        return [msg_to_dict(v, max_array) for v in msg]
    return msg


def fill_msg(msg: Any, data: dict[str, Any]) -> Any:
    """Set fields of a ROS message (or request) from a dict, recursively."""
    fields = msg.get_fields_and_field_types()
    for k, v in data.items():
        if k not in fields:
            raise ValueError(f"{type(msg).__name__} has no field {k!r} (fields: {', '.join(fields)})")
        cur = getattr(msg, k)
        if hasattr(cur, "get_fields_and_field_types") and isinstance(v, dict):
            fill_msg(cur, v)
        else:
            setattr(msg, k, v)
    return msg


class _Tool:
    """The tool's own ROS node, started on first use: a listing answered from the cell's graph cache needs none."""

    def __init__(self) -> None:
        self._node: Any = None
        self._executor: Any = None

    def _start(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        rclpy.init()
        self.rclpy = rclpy
        self._node = rclpy.create_node(f"m2s_cli_{os.getpid()}")
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(self._node)

    @property
    def node(self) -> Any:
        if self._node is None:
            self._start()
        return self._node

    @property
    def executor(self) -> Any:
        if self._executor is None:
            self._start()
        return self._executor

    def view(self, show_all: bool = False) -> GraphView:
        """The graph as this node's cache holds it now."""
        return graph_view(self.node, show_all)

    def discover(self, show_all: bool = False) -> GraphView:
        """Spin until consecutive views agree and are settled (and hold the cell's roster); at most MAX_DISCOVERY_S."""
        domain = int(os.environ.get("ROS_DOMAIN_ID", "0"))
        cached = read_graph_cache(domain, show_all)
        if cached is not None:  # the running cell's probe has seen the whole graph: answer at once
            return cached
        roster = cell_roster(domain)
        min_wait, stable = (DISCOVERY_WAIT_S, STABLE_S) if roster is None else (ROSTER_WAIT_S, ROSTER_STABLE_S)
        start = time.monotonic()
        last: GraphView | None = None
        same_since = start
        while True:
            self.executor.spin_once(timeout_sec=POLL_S)
            now = time.monotonic()
            v = self.view(show_all)
            complete = v.complete(roster)
            if last is None or (v.nodes, v.topics, v.services) != (last.nodes, last.topics, last.services):
                last, same_since = v, now
            elif complete and now - start >= min_wait and now - same_since >= stable:
                return v
            if now - start >= MAX_DISCOVERY_S:
                missing = sorted(roster - v.nodes) if roster else []
                print(f"m2s: the graph did not settle within {MAX_DISCOVERY_S:.0f} s"
                      f"{f' (missing {missing})' if missing else ''}; the answer may be incomplete", file=sys.stderr)
                return v

    def topic_type(self, topic: str) -> str:
        for _ in range(3):
            for name, types in self.node.get_topic_names_and_types():
                if name == topic:
                    return types[0]
            self.discover()
        raise SystemExit(f"topic {topic} not found in the graph (ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')})")

    def service_type(self, service: str) -> str:
        for _ in range(3):
            for name, types in self.node.get_service_names_and_types():
                if name == service:
                    return types[0]
            self.discover()
        raise SystemExit(f"service {service} not found in the graph")

    def qos_for(self, topic: str) -> Any:
        """Match the publishers' reliability and durability, as ros2 topic echo does."""
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        infos = self.node.get_publishers_info_by_topic(topic)
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos) if infos else True
        latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos) if infos else False
        return QoSProfile(
            depth=10,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )

    def close(self) -> None:
        if self._node is None:
            return
        self._node.destroy_node()
        if self.rclpy.ok():
            self.rclpy.shutdown()


def _cmd_topic_list(t: _Tool, a: argparse.Namespace) -> int:
    for name, types in sorted(t.discover(a.all).topics):
        print(f"{name} [{', '.join(types)}]" if a.show_types else name)
    return 0


def _cmd_topic_echo(t: _Tool, a: argparse.Namespace) -> int:
    from m2s_ros.ros.client import import_type

    t.discover()
    msg_type = import_type(t.topic_type(a.topic))
    count = [0]

    def cb(msg: Any) -> None:
        print(json.dumps(msg_to_dict(msg), indent=2, default=str))
        print("---", flush=True)
        count[0] += 1

    t.node.create_subscription(msg_type, a.topic, cb, t.qos_for(a.topic))
    end = time.monotonic() + a.timeout if a.timeout else None
    while (not a.once or count[0] == 0) and (end is None or time.monotonic() < end):
        t.executor.spin_once(timeout_sec=0.1)
    return 0 if count[0] else 1


def _cmd_topic_hz(t: _Tool, a: argparse.Namespace) -> int:
    from m2s_ros.ros.client import import_type

    t.discover()
    msg_type = import_type(t.topic_type(a.topic))
    stamps: list[float] = []
    t.node.create_subscription(msg_type, a.topic, lambda _m: stamps.append(time.monotonic()), t.qos_for(a.topic))
    start = time.monotonic()
    last_print = start
    while time.monotonic() - start < a.duration:
        t.executor.spin_once(timeout_sec=0.05)
        if not a.json and time.monotonic() - last_print >= 1.0 and len(stamps) > 1:
            last_print = time.monotonic()
            recent = [s for s in stamps if s > last_print - a.window]
            if len(recent) > 1:
                print(f"average rate: {(len(recent) - 1) / (recent[-1] - recent[0]):.2f} Hz over {len(recent)} msgs",
                      flush=True)
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
    periods = [b - a_ for a_, b in zip(stamps, stamps[1:])]
    result = {"topic": a.topic, "rate_hz": rate, "messages": len(stamps),
              "period_max_s": max(periods) if periods else None}
    print(json.dumps(result) if a.json else f"{a.topic}: {rate:.2f} Hz ({len(stamps)} messages)")
    return 0 if stamps else 1


def _cmd_service_list(t: _Tool, a: argparse.Namespace) -> int:
    for name, types in sorted(t.discover(a.all).services):
        print(f"{name} [{', '.join(types)}]" if a.show_types else name)
    return 0


def _cmd_service_call(t: _Tool, a: argparse.Namespace) -> int:
    from m2s_ros.ros.client import import_type
    from m2s_ros.ros.framework import JSON_SRV

    t.discover()
    type_name = t.service_type(a.service)
    srv = import_type(type_name)
    client = t.node.create_client(srv, a.service)
    if not client.wait_for_service(timeout_sec=5.0):
        print(f"service {a.service} not available", file=sys.stderr)
        return 1
    req = srv.Request()
    if srv is JSON_SRV:
        req.load_namespace = a.args or "{}"
    elif a.args:
        text = a.args.strip()
        data = {"data": text.lower() in ("true", "1", "yes")} if text.lower() in ("true", "false", "1", "0", "yes", "no") else json.loads(text)
        fill_msg(req, data)
    future = client.call_async(req)
    t.executor.spin_until_future_complete(future, timeout_sec=a.timeout)
    if not future.done():
        print(f"{a.service}: no answer within {a.timeout} s", file=sys.stderr)
        return 1
    res = future.result()
    if srv is JSON_SRV:
        try:
            print(json.dumps(json.loads(res.message), indent=2))
        except json.JSONDecodeError:
            print(res.message)
        return 0 if res.success else 1
    print(json.dumps(msg_to_dict(res), indent=2, default=str))
    return 0 if getattr(res, "success", True) else 1


def _cmd_node_list(t: _Tool, a: argparse.Namespace) -> int:
    view = t.discover(a.all)
    names = set(view.nodes)
    if not view.settled:
        # discovery ran out of time: a node's /<node>/health can be known before its node entry is
        names |= {srv[: -len("/health")] for srv, _ in view.services if srv.endswith("/health")}
    for n in sorted(names):
        print(n)
    return 0


def _param_value_from_text(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _param_service(t: _Tool, node: str, srv_type: Any, suffix: str, req: Any) -> Any:
    """Call /<node>/<suffix> (a parameter service); None with the reason on stderr when it does not answer."""
    client = t.node.create_client(srv_type, f"{node}/{suffix}")
    try:
        if not client.wait_for_service(timeout_sec=5.0):
            print(f"node {node} not found", file=sys.stderr)
            return None
        future = client.call_async(req)
        t.executor.spin_until_future_complete(future, timeout_sec=5.0)
        if future.result() is None:
            print(f"{node}/{suffix}: no answer", file=sys.stderr)
        return future.result()
    finally:
        t.node.destroy_client(client)


def _type_name(type_id: int) -> str:
    from rclpy.parameter import Parameter

    return Parameter.Type(type_id).name.lower()


def _descriptor_dict(d: Any, value: Any = None) -> dict[str, Any]:
    out: dict[str, Any] = {"name": d.name, "type": _type_name(d.type), "description": d.description,
                           "read_only": bool(d.read_only)}
    if d.additional_constraints:
        out["constraints"] = d.additional_constraints
    for r in list(d.floating_point_range) + list(d.integer_range):
        out["range"] = {"min": r.from_value, "max": r.to_value, "step": r.step}
    if value is not None:
        out["value"] = value
    return out


def _describe(t: _Tool, node: str, names: list[str]) -> list[Any] | None:
    from rcl_interfaces.srv import DescribeParameters

    res = _param_service(t, node, DescribeParameters, "describe_parameters", DescribeParameters.Request(names=names))
    return None if res is None else list(res.descriptors)


def _coerce_for(descriptor: Any, value: Any, text: str) -> Any:
    """`m2s param set n x 1` on a double sets 1.0, on a string "1" (ros2cli would refuse both)."""
    from rclpy.parameter import Parameter

    kind = Parameter.Type(descriptor.type) if descriptor is not None else Parameter.Type.NOT_SET
    if kind == Parameter.Type.DOUBLE and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if kind == Parameter.Type.DOUBLE_ARRAY and isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return [float(v) for v in value]
    if kind == Parameter.Type.STRING and not isinstance(value, str):
        return text
    return value


def _cmd_param(t: _Tool, a: argparse.Namespace) -> int:
    from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
    from rclpy.parameter import Parameter, parameter_value_to_python

    node = a.node if a.node.startswith("/") else f"/{a.node}"
    if a.action == "list":
        res = _param_service(t, node, ListParameters, "list_parameters", ListParameters.Request())
        if res is None:
            return 1
        names = sorted(res.result.names)
        if a.json:
            descriptors = _describe(t, node, names) or []
            print(json.dumps({"node": node, "parameters": [_descriptor_dict(d) for d in descriptors]}))
        else:
            for name in names:
                print(name)
        return 0
    if a.name is None:
        print(f"param {a.action} needs a parameter name", file=sys.stderr)
        return 2
    if a.action in ("get", "describe"):
        res = _param_service(t, node, GetParameters, "get_parameters", GetParameters.Request(names=[a.name]))
        if res is None:
            return 1
        if not res.values or res.values[0].type == 0:
            print(f"parameter {a.name} not set on {node}", file=sys.stderr)
            return 1
        value = parameter_value_to_python(res.values[0])
        if a.action == "get":
            print(json.dumps(value))
            return 0
        descriptors = _describe(t, node, [a.name])
        if not descriptors:
            return 1
        info = _descriptor_dict(descriptors[0], value)
        if a.json:
            print(json.dumps({"node": node, **info}))
            return 0
        print(f"Parameter name: {info['name']}\n  Type: {info['type']}")
        if info["description"]:
            print(f"  Description: {info['description']}")
        print("  Constraints:")
        if "range" in info:
            print(f"    Min value: {info['range']['min']}\n    Max value: {info['range']['max']}")
        print(f"    Read only: {str(info['read_only']).lower()}")
        if "constraints" in info:
            print(f"    {info['constraints']}")
        print(f"  Value: {json.dumps(value)}")
        return 0
    if a.value is None:
        print("param set needs a value", file=sys.stderr)
        return 2
    descriptors = _describe(t, node, [a.name])
    value = _coerce_for(descriptors[0] if descriptors else None, _param_value_from_text(a.value), a.value)
    res = _param_service(t, node, SetParameters, "set_parameters",
                         SetParameters.Request(parameters=[Parameter(a.name, value=value).to_parameter_msg()]))
    if res is None:
        return 1
    r = res.results[0]
    hint = ""
    if not r.successful and descriptors and descriptors[0].read_only and descriptors[0].additional_constraints:
        hint = f" ({descriptors[0].additional_constraints})"  # why it is read-only, as the node declared it
    print("Set parameter successful" if r.successful else f"Setting parameter failed: {r.reason}{hint}")
    return 0 if r.successful else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="m2s", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="group", required=True)

    topic = sub.add_parser("topic").add_subparsers(dest="cmd", required=True)
    tl = topic.add_parser("list")
    tl.add_argument("-t", "--show-types", action="store_true")
    tl.add_argument("-a", "--all", action="store_true", help="also the tool's own and hidden nodes' topics")
    tl.set_defaults(fn=_cmd_topic_list)
    te = topic.add_parser("echo")
    te.add_argument("topic")
    te.add_argument("--once", action="store_true")
    te.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (0 = never)")
    te.set_defaults(fn=_cmd_topic_echo)
    th = topic.add_parser("hz")
    th.add_argument("topic")
    th.add_argument("--duration", type=float, default=5.0)
    th.add_argument("--window", type=float, default=2.0)
    th.add_argument("--json", action="store_true")
    th.set_defaults(fn=_cmd_topic_hz)

    service = sub.add_parser("service").add_subparsers(dest="cmd", required=True)
    sl = service.add_parser("list")
    sl.add_argument("-t", "--show-types", action="store_true")
    sl.add_argument("-a", "--all", action="store_true", help="also the hidden nodes' services")
    sl.set_defaults(fn=_cmd_service_list)
    sc = service.add_parser("call")
    sc.add_argument("service")
    sc.add_argument("args", nargs="?", default=None, help="JSON request (or true/false for SetBool)")
    sc.add_argument("--timeout", type=float, default=30.0)
    sc.set_defaults(fn=_cmd_service_call)

    node = sub.add_parser("node").add_subparsers(dest="cmd", required=True)
    nl = node.add_parser("list")
    nl.add_argument("-a", "--all", action="store_true", help="also hidden nodes (orchestrator probe, other m2s tools)")
    nl.set_defaults(fn=_cmd_node_list)

    param = sub.add_parser("param", help="get | set | list NODE | describe NODE NAME")
    param.add_argument("action", choices=["get", "set", "list", "describe"])
    param.add_argument("node")
    param.add_argument("name", nargs="?")
    param.add_argument("value", nargs="?")
    param.add_argument("--json", action="store_true", help="list, describe: one JSON object")
    param.set_defaults(fn=_cmd_param)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    tool = _Tool()
    try:
        return int(args.fn(tool, args) or 0)
    except KeyboardInterrupt:
        return 130
    finally:
        tool.close()


if __name__ == "__main__":
    sys.exit(main())
