"""A ROS client for tools and tests: its own context in a given domain, a background executor, blocking calls."""
from __future__ import annotations

import importlib
import json
import threading
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import SetBool, Trigger

from m2s_ros.ros.framework import JSON_SRV, QOS_DEFAULT, JsonServiceError, call_blocking, dumps


def import_type(type_name: str) -> Any:
    """'std_msgs/msg/String' (or 'std_msgs/String') -> the Python class."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        raise ValueError(f"bad type name {type_name!r}")
    pkg, kind, name = parts
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


class RosClient:
    """Calls services and reads topics in `domain_id` from a private context; close() when done."""

    def __init__(self, domain_id: int | None = None, name: str = "m2s_client"):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - shutdown races end the spin thread quietly
            pass

    def _call(self, srv_type: Any, service: str, request: Any, timeout: float) -> Any:
        client = self.node.create_client(srv_type, service)
        try:
            return call_blocking(client, service, request, timeout, wait_s=10.0)
        finally:
            self.node.destroy_client(client)

    def call_json_raw(self, service: str, text: str, timeout: float = 10.0) -> dict[str, Any]:
        """Send raw text (for malformed-input tests); returns the parsed reply, ok or not."""
        req = JSON_SRV.Request()
        req.load_namespace = text
        res = self._call(JSON_SRV, service, req, timeout)
        return json.loads(res.message)

    def call_json(self, service: str, payload: dict[str, Any], timeout: float = 10.0, check: bool = True) -> dict[str, Any]:
        """JSON service call; raises JsonServiceError on an error reply when `check`."""
        data = self.call_json_raw(service, dumps(payload), timeout)
        if check and not data.get("ok", False):
            err = data.get("error", {})
            raise JsonServiceError(err.get("code", "error"), err.get("message", json.dumps(data)))
        return data

    def call_trigger(self, service: str, timeout: float = 10.0) -> tuple[bool, str]:
        res = self._call(Trigger, service, Trigger.Request(), timeout)
        return bool(res.success), str(res.message)

    def call_setbool(self, service: str, value: bool, timeout: float = 10.0) -> tuple[bool, str]:
        req = SetBool.Request()
        req.data = bool(value)
        res = self._call(SetBool, service, req, timeout)
        return bool(res.success), str(res.message)

    def wait_for_message(self, topic: str, msg_type: Any, timeout: float = 10.0, qos: QoSProfile | None = None) -> Any:
        """First message on `topic` within `timeout` s, or None."""
        got: list[Any] = []
        done = threading.Event()

        def cb(msg: Any) -> None:
            if not got:
                got.append(msg)
                done.set()

        sub = self.node.create_subscription(msg_type, topic, cb, qos or QOS_DEFAULT)
        try:
            done.wait(timeout)
        finally:
            self.node.destroy_subscription(sub)
        return got[0] if got else None

    def publisher(self, topic: str, msg_type: Any, qos: QoSProfile | None = None) -> Any:
        return self.node.create_publisher(msg_type, topic, qos or QOS_DEFAULT)

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001
            pass
        self.node.destroy_node()
        if self.context.ok():
            rclpy.shutdown(context=self.context)
        self._thread.join(timeout=2.0)

    def __enter__(self) -> "RosClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
