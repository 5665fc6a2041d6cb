"""`m2s`: the ros2cli habits that PyPI lacks (topic list|echo|hz, service list|call, node list, param get|set).

Like ros2cli it honours ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE from the environment.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

DISCOVERY_WAIT_S = 1.5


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
    def __init__(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node(f"m2s_cli_{os.getpid()}")
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)

    def _graph_size(self) -> tuple[int, int, int]:
        return (len(self.node.get_node_names_and_namespaces()), len(self.node.get_topic_names_and_types()),
                len(self.node.get_service_names_and_types()))

    def discover(self) -> None:
        """Let discovery run: at least DISCOVERY_WAIT_S, then until the graph stops growing (at most 4x that)."""
        start = time.monotonic()
        last, stable_since = self._graph_size(), time.monotonic()
        while time.monotonic() - start < 4 * DISCOVERY_WAIT_S:
            self.executor.spin_once(timeout_sec=0.1)
            size = self._graph_size()
            if size != last:
                last, stable_since = size, time.monotonic()
            elif time.monotonic() - start >= DISCOVERY_WAIT_S and time.monotonic() - stable_since >= 1.0:
                break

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
        self.node.destroy_node()
        if self.rclpy.ok():
            self.rclpy.shutdown()


def _cmd_topic_list(t: _Tool, a: argparse.Namespace) -> int:
    t.discover()
    for name, types in sorted(t.node.get_topic_names_and_types()):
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
    t.discover()
    for name, types in sorted(t.node.get_service_names_and_types()):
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
    t.discover()
    me = t.node.get_name()
    names = {f"{ns.rstrip('/')}/{name}" for name, ns in t.node.get_node_names_and_namespaces()
             if name != me and not name.startswith("m2s_cli_")}
    # every node of the cell answers /<node>/health; its service can be discovered before its node entry is
    names |= {srv[: -len("/health")] for srv, _ in t.node.get_service_names_and_types() if srv.endswith("/health")}
    for n in sorted(names):
        print(n)
    return 0


def _param_value_from_text(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _cmd_param(t: _Tool, a: argparse.Namespace) -> int:
    from rcl_interfaces.srv import GetParameters, SetParameters
    from rclpy.parameter import Parameter, parameter_value_to_python

    node = a.node if a.node.startswith("/") else f"/{a.node}"
    if a.action == "get":
        client = t.node.create_client(GetParameters, f"{node}/get_parameters")
        req = GetParameters.Request(names=[a.name])
    else:
        if a.value is None:
            print("param set needs a value", file=sys.stderr)
            return 2
        client = t.node.create_client(SetParameters, f"{node}/set_parameters")
        req = SetParameters.Request(parameters=[Parameter(a.name, value=_param_value_from_text(a.value)).to_parameter_msg()])
    if not client.wait_for_service(timeout_sec=5.0):
        print(f"node {node} not found", file=sys.stderr)
        return 1
    future = client.call_async(req)
    t.executor.spin_until_future_complete(future, timeout_sec=5.0)
    res = future.result()
    if res is None:
        print("no answer", file=sys.stderr)
        return 1
    if a.action == "get":
        if not res.values or res.values[0].type == 0:
            print(f"parameter {a.name} not set on {node}", file=sys.stderr)
            return 1
        print(json.dumps(parameter_value_to_python(res.values[0])))
        return 0
    r = res.results[0]
    print("Set parameter successful" if r.successful else f"Setting parameter failed: {r.reason}")
    return 0 if r.successful else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="m2s", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="group", required=True)

    topic = sub.add_parser("topic").add_subparsers(dest="cmd", required=True)
    tl = topic.add_parser("list")
    tl.add_argument("-t", "--show-types", action="store_true")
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
    sl.set_defaults(fn=_cmd_service_list)
    sc = service.add_parser("call")
    sc.add_argument("service")
    sc.add_argument("args", nargs="?", default=None, help="JSON request (or true/false for SetBool)")
    sc.add_argument("--timeout", type=float, default=30.0)
    sc.set_defaults(fn=_cmd_service_call)

    node = sub.add_parser("node").add_subparsers(dest="cmd", required=True)
    node.add_parser("list").set_defaults(fn=_cmd_node_list)

    param = sub.add_parser("param")
    param.add_argument("action", choices=["get", "set"])
    param.add_argument("node")
    param.add_argument("name")
    param.add_argument("value", nargs="?")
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
