"""A ROS client for tools and tests: its own context in a given domain, a background executor, blocking calls."""
from __future__ import annotations

import importlib
import json
import sys
import threading
import time
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from rclpy.wait_for_message import wait_for_message as rclpy_wait_for_message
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
    """Calls services and reads topics in `domain_id` from a private context; close() when done.

    rclpy's executor is not safe against entities destroyed from another thread while it waits (ros2/rclpy#1206,
    #1284); once that ended the spin thread and left every later call of a test module unanswered. So service
    clients are created once and kept, and wait_for_message subscribes on a second node that no executor spins.
    """

    def __init__(self, domain_id: int | None = None, name: str = "m2s_client"):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.executor.add_node(self.node)
        self._lock = threading.Lock()
        self._clients: dict[tuple[Any, str], Any] = {}
        self._reader = rclpy.create_node(f"{name}_reader", context=self.context)
        self._reader_lock = threading.Lock()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        # spin_once in a loop, not spin(): one failed wake-up must not end the thread that delivers every answer
        while not self._closing.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except ExternalShutdownException:
                return
            except Exception as e:  # noqa: BLE001 - log and keep spinning; at close, shutdown races end the loop
                if self._closing.is_set() or not self.context.ok():
                    return
                print(f"m2s RosClient: executor error ignored: {type(e).__name__}: {e}", file=sys.stderr)

    def service_client(self, srv_type: Any, service: str) -> Any:
        """One kept client per (type, service), shared by every call."""
        with self._lock:
            client = self._clients.get((srv_type, service))
            if client is None:
                client = self._clients[(srv_type, service)] = self.node.create_client(srv_type, service)
            return client

    def _call(self, srv_type: Any, service: str, request: Any, timeout: float) -> Any:
        return call_blocking(self.service_client(srv_type, service), service, request, timeout, wait_s=10.0)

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
        """First message on `topic` within `timeout` s, or None (a latched topic's last message counts)."""
        deadline = time.monotonic() + timeout
        with self._reader_lock:
            while (left := deadline - time.monotonic()) > 0:
                ok, msg = rclpy_wait_for_message(msg_type, self._reader, topic, qos_profile=qos or QOS_DEFAULT,
                                                 time_to_wait=left)
                if ok:
                    return msg
        return None

    def publisher(self, topic: str, msg_type: Any, qos: QoSProfile | None = None) -> Any:
        return self.node.create_publisher(msg_type, topic, qos or QOS_DEFAULT)

    def close(self) -> None:
        self._closing.set()
        try:
            self.executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001
            pass
        self.node.destroy_node()
        self._reader.destroy_node()
        if self.context.ok():
            rclpy.shutdown(context=self.context)
        self._thread.join(timeout=2.0)

    def __enter__(self) -> "RosClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
