"""The node framework: JSON-in-String topics and JSON services validated against msg_schemas/, one error format,
QoS presets, and a multi-threaded executor with a reentrant callback group.

The JSON service rides on diagnostic_msgs/srv/AddDiagnostics (request `load_namespace` = JSON, response
`success` + `message` = JSON), the one standard type with a string each way; `JSON_SRV` is the one place to change.
"""
from __future__ import annotations

import json
import threading
import time
import traceback
import uuid
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.srv import AddDiagnostics
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from std_srvs.srv import Trigger

from m2s_ros.core.cell_config import CellConfig, default_config_path, load_params
from m2s_ros.core.schemas import SchemaError, parse_json, validate
from m2s_ros.core.validate import DEFAULT_LIMITS, InvalidInput, PayloadLimits, loads, redact_secrets

JSON_SRV = AddDiagnostics

QOS_DEFAULT = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
QOS_LATCHED = QoSProfile(
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
QOS_SENSOR = QoSProfile(depth=2, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)


class JsonServiceError(Exception):
    """A clean, reportable failure: becomes {"ok": false, "error": {"code", "message"}}."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def to_json(self) -> dict[str, Any]:
        return error_reply(self.code, self.message)


def error_reply(code: str, message: str) -> dict[str, Any]:
    return {"ok": False, "error": {"code": code, "message": message}}


def _short(e: Exception | str, n: int = 500) -> str:
    """An error's text cut to `n` characters (a refused 5 MB string must not come back in the reply or the log),
    with the environment's secrets (API keys) redacted."""
    text = str(e)
    text = text if len(text) <= n else text[:n] + f"... ({len(text)} characters)"
    return redact_secrets(text)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def pose_array(frame_id: str, transforms: list[np.ndarray], stamp: Any = None) -> Any:
    """geometry_msgs/PoseArray of 4x4 poses in `frame_id`."""
    from geometry_msgs.msg import Pose, PoseArray

    from m2s_ros.core.geometry import pose_to_pq

    msg = PoseArray()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    for T in transforms:
        p, q = pose_to_pq(T)
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p)
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
        msg.poses.append(pose)
    return msg


def dumps(payload: Any) -> str:
    """JSON text of a payload; numpy arrays and scalars allowed; NaN refused (not valid JSON)."""
    return json.dumps(payload, default=_json_default, allow_nan=False)


def call_blocking(client: Any, name: str, request: Any, timeout: float, wait_s: float = 5.0,
                  resend_s: float | None = None) -> Any:
    """Call a service and wait for the answer (the client's node must be spun by another thread). With `resend_s`
    (idempotent requests only) the request is sent again each `resend_s` without an answer, until `timeout`."""
    if not client.wait_for_service(timeout_sec=min(timeout, wait_s)):
        raise JsonServiceError("unavailable", f"service {name} is not available")
    return await_reply(client, name, request, timeout, resend_s)[0]


def await_reply(client: Any, name: str, request: Any, timeout: float, resend_s: float | None = None,
                abort: Callable[[], str | None] | None = None) -> tuple[Any, int]:
    """(response, requests sent): send `request`, and again each `resend_s` without an answer (a request in
    flight when its server was killed is lost with it, as is one sent before discovery noticed the death; the
    restarted server answers the next), until `timeout`; the first answer is taken. `abort`, asked about once a
    second, says why no answer will come (its server died with the request): the wait ends `server_lost`."""
    done = threading.Event()
    futures = []

    def answered(f: Any) -> bool:  # a copy's "in progress" is no answer: the first copy's is awaited
        return f.done() and getattr(f.result(), "message", None) != IN_PROGRESS_REPLY

    def send() -> None:
        f = client.call_async(request)
        f.add_done_callback(lambda _f: done.set())
        futures.append(f)

    send()
    t_end = time.monotonic() + timeout
    t_send = time.monotonic()
    while True:
        wait = min(t_end, t_send + (resend_s or timeout)) - time.monotonic()
        done.wait(max(0.0, min(wait, 1.0) if abort else wait))
        done.clear()
        if any(answered(f) for f in futures):
            break
        lost = abort() if abort else None
        if lost:
            for f in futures:
                client.remove_pending_request(f)
            raise JsonServiceError("server_lost", f"{name}: {lost}; the request was lost with it")
        now = time.monotonic()
        if now >= t_end:
            for f in futures:
                client.remove_pending_request(f)
            raise JsonServiceError("timeout", f"{name} did not answer within {timeout:.1f} s"
                                              + (f" ({len(futures)} requests sent)" if len(futures) > 1 else ""))
        if resend_s and now >= t_send + resend_s:
            send()
            t_send = now
    future = next(f for f in futures if answered(f))
    for f in futures:
        if not f.done():
            client.remove_pending_request(f)
    return future.result(), len(futures)


class JsonPublisher:
    """Publishes dicts as std_msgs/String after schema validation (the schema field is filled in)."""

    def __init__(self, node: Node, topic: str, schema: str, qos: QoSProfile):
        self._pub = node.create_publisher(String, topic, qos)
        self._schema = schema
        self.topic = topic

    def publish(self, payload: dict[str, Any]) -> None:
        payload = {"schema": self._schema, **payload}
        validate(json.loads(dumps(payload)), self._schema)
        self._pub.publish(String(data=dumps(payload)))


REQUEST_KEY = "_request"  # a JSON request's idempotency key: taken off before the schema, one reply per key
IN_PROGRESS_REPLY = json.dumps({"ok": False, "error": {"code": "in_progress", "message": "a copy of this request is "
                                                       "being answered"}})
_REPLY_TTL_S = 600.0


class _Replies:
    """Replies by idempotency key, for a while: a copy of a request answered already gets the same reply (one still
    being answered is told so at once, see json_service). Bounded (the oldest go first)."""

    def __init__(self, size: int = 256) -> None:
        self._lock = threading.Lock()
        self._by_key: dict[str, tuple[float, threading.Event, list]] = {}
        self._size = size

    def claim(self, key: str) -> tuple[bool, threading.Event, list]:
        """(first, event, slot): the first caller answers, fills slot and sets event; a later one reads slot once
        event is set."""
        with self._lock:
            now = time.monotonic()
            hit = self._by_key.get(key)
            if hit is not None and now - hit[0] < _REPLY_TTL_S:
                return False, hit[1], hit[2]
            if len(self._by_key) >= self._size:
                for k in sorted(self._by_key, key=lambda k: self._by_key[k][0])[: self._size // 4]:
                    del self._by_key[k]
            entry = (now, threading.Event(), [])
            self._by_key[key] = entry
            return True, entry[1], entry[2]


def take_request_key(text: str, limits: PayloadLimits = DEFAULT_LIMITS) -> tuple[str | None, str]:
    """(key, text without it) of a JSON request; (None, text) when it has none (or is not JSON: the schema check
    will say so)."""
    if f'"{REQUEST_KEY}"' not in text:
        return None, text
    try:
        raw = loads(text, limits)
    except InvalidInput:
        return None, text
    key = raw.pop(REQUEST_KEY, None) if isinstance(raw, dict) else None
    if not isinstance(key, str) or not 0 < len(key) <= 64:
        return None, text
    return key, json.dumps(raw)


class JsonClient:
    """Blocking JSON service client; safe inside callbacks of a node spun by a multi-threaded executor."""

    def __init__(self, node: Node, name: str, cb_group: ReentrantCallbackGroup):
        self._client = node.create_client(JSON_SRV, name, callback_group=cb_group)
        self.name = name
        self.resends = 0  # requests sent again for want of an answer (see call)

    def call(self, payload: dict[str, Any], timeout: float = 10.0, resend_s: float | None = None,
             abort: Callable[[], str | None] | None = None) -> dict[str, Any]:
        """One request; the reply's JSON. With `resend_s` (idempotent requests only) the request is sent again each
        `resend_s` without an answer, until `timeout`: a request in flight when its server was killed is lost with it,
        and so is one sent before discovery has noticed the death; the restarted server answers the next one."""
        if not self._client.wait_for_service(timeout_sec=min(timeout, 5.0)):
            raise JsonServiceError("unavailable", f"service {self.name} is not available")
        req = JSON_SRV.Request()
        # a resent request carries one key (REQUEST_KEY): a live server that is only slow answers its copies from
        # the first one's reply instead of doing the work again (a queue of copies once held a planner for 20 s)
        req.load_namespace = dumps({REQUEST_KEY: uuid.uuid4().hex, **payload} if resend_s else payload)
        res, sent = await_reply(self._client, self.name, req, timeout, resend_s, abort)
        self.resends += sent - 1
        if res is None:
            raise JsonServiceError("no_response", f"{self.name} returned no response")
        try:
            data = json.loads(res.message)
        except json.JSONDecodeError as e:
            raise JsonServiceError("bad_response", f"{self.name} answered malformed JSON: {e}") from e
        if not data.get("ok", res.success):
            err = data.get("error", {})
            raise JsonServiceError(err.get("code", "error"), err.get("message", res.message))
        return data


@dataclass(frozen=True)
class ParamSpec:
    """A node parameter declared with its type (that of `default`), description, range and whether it is live.

    `name` is dotted for a nested key of the node's params section (`planning.speed_scale`). The params file and
    `-p name:=value` only override `default`. A live parameter may change at run time (`m2s param set`) and the
    node's `on_parameters_changed` applies it; any other is read once at start-up, and setting it is refused.
    """

    name: str
    default: Any
    description: str
    range: tuple[float, float] | None = None  # inclusive bounds, numbers only
    live: bool = False

    def coerce(self, value: Any) -> Any:
        """`value` as the default's type (an integer where a float is declared is fine); ValueError otherwise."""
        d = self.default
        if isinstance(d, bool):
            ok = isinstance(value, bool)
        elif isinstance(d, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        elif isinstance(d, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(d, str):
            ok = isinstance(value, str)
        elif isinstance(d, (list, tuple)) and d:
            ok = isinstance(value, (list, tuple)) and len(value) > 0
            value = [type(d[0])(v) for v in value] if ok else value
        else:
            raise TypeError(f"parameter {self.name}: a default of type {type(d).__name__} cannot be declared")
        if not ok:
            raise ValueError(f"parameter {self.name} must be a {type(d).__name__}, got {value!r}")
        return value

    def descriptor(self) -> ParameterDescriptor:
        desc = ParameterDescriptor(
            name=self.name, type=Parameter.Type.from_parameter_value(self.default).value,
            description=self.description, read_only=not self.live,
            additional_constraints="live: applies from the next request" if self.live
            else "read at start-up: set it in the params file or with -p, then restart the node")
        if self.range is not None and isinstance(self.default, float):
            desc.floating_point_range = [FloatingPointRange(from_value=float(self.range[0]),
                                                            to_value=float(self.range[1]), step=0.0)]
        elif self.range is not None and isinstance(self.default, int) and not isinstance(self.default, bool):
            desc.integer_range = [IntegerRange(from_value=int(self.range[0]), to_value=int(self.range[1]), step=1)]
        return desc


def _nested_get(d: dict[str, Any], dotted: str) -> Any:
    for k in dotted.split("."):
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _nested_set(d: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    for k in keys[:-1]:
        d = d.setdefault(k, {})
    d[keys[-1]] = value


# rmw_fastrtps drops a response whose client's reply reader it has not matched within 100 ms (rclpy only warns);
# on a loaded machine a new client's first answer is lost that way, so the answer is sent again until it goes out.
RESPONSE_RESEND_S = 5.0
_SEND_TIMEOUT = "failed to send response (timeout)"
_warnings_lock = threading.Lock()  # catch_warnings swaps process-wide state


def resend_on_timeout(service: Any, logger: Any, within_s: float = RESPONSE_RESEND_S) -> Any:
    """Wrap `service.send_response` so that a response the middleware timed out on is sent again for `within_s`."""
    send = service.send_response

    def send_response(response: Any, header: Any) -> None:
        deadline = time.monotonic() + within_s
        while True:
            with _warnings_lock, warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                send(response, header)
            if not any(_SEND_TIMEOUT in str(w.message) for w in caught):
                return
            if time.monotonic() > deadline:
                logger.error(f"{service.srv_name}: the client never matched; its response is lost")
                return
            time.sleep(0.05)

    service.send_response = send_response
    return service


class M2SNode(Node):
    """Base class of every m2s_ros node: config, JSON I/O helpers, /<node>/health."""

    def __init__(self, node_name: str, **kwargs: Any):
        super().__init__(node_name, automatically_declare_parameters_from_overrides=True, **kwargs)
        self.cb_group = ReentrantCallbackGroup()
        self._param_specs: dict[str, ParamSpec] = {}
        self._declaring: set[str] = set()
        if not self.has_parameter("config_file"):
            self.declare_parameter("config_file", str(default_config_path()))
        self.params: dict[str, Any] = {}
        if not any(name.startswith("cell.") for name in self._parameters):
            # started without a params file (`ros2 run`, in-process tests): read config_file; with `--params-file`
            # rcl has parsed it already (the `/**` section merged with the node's), so it is not read again
            config_file = self.get_parameter("config_file").value or str(default_config_path())
            self.params = load_params(config_file, self.get_name())
        self._overlay_ros_parameters()
        self.cell = CellConfig.from_params(self.params)
        self.create_service(Trigger, f"/{self.get_name()}/health", self._on_health, callback_group=self.cb_group)

    def create_service(self, srv_type: Any, srv_name: str, callback: Callable[..., Any], **kwargs: Any) -> Any:
        """Node.create_service whose responses survive a client that is not fully discovered yet."""
        return resend_on_timeout(super().create_service(srv_type, srv_name, callback, **kwargs), self.get_logger())

    # -- parameters -----------------------------------------------------------------------------------------
    def _overlay_ros_parameters(self) -> None:
        """The node's ROS parameters (params file and `-p name:=value`, dotted names = nested keys) over what was
        read from config_file."""
        for name, param in self._parameters.items():
            if name in ("config_file", "use_sim_time", "start_type_description_service") or param.value is None:
                continue
            _nested_set(self.params, name, param.value)

    def param(self, name: str, default: Any = None) -> Any:
        """A node parameter (top-level key of its params section), or `default`."""
        if self.has_parameter(name) and self.get_parameter(name).value is not None:
            return self.get_parameter(name).value
        return self.params.get(name, default)

    def declare_params(self, specs: Sequence[ParamSpec]) -> dict[str, Any]:
        """Declare typed, described parameters (value: params file or -p, else the default) and return the values.

        Once a node declares any, a run-time set is checked: a live parameter is applied by `on_parameters_changed`,
        a read-only one is refused by rclpy, and any other (an undeclared key of the params section) is refused with
        the reason that it is read only at start-up.
        """
        values = {}
        for spec in specs:
            given = _nested_get(self.params, spec.name)
            value = spec.coerce(spec.default if given is None else given)
            self._declaring.add(spec.name)
            try:
                if self.has_parameter(spec.name):  # declared untyped from the overrides: give it its type and rules
                    self.set_descriptor(spec.name, spec.descriptor(),
                                        Parameter(spec.name, value=value).get_parameter_value())
                else:
                    self.declare_parameter(spec.name, value, spec.descriptor())
            finally:
                self._declaring.discard(spec.name)
            _nested_set(self.params, spec.name, value)
            self._param_specs[spec.name] = spec
            values[spec.name] = value
        if specs and not self.__dict__.get("_param_callbacks_added"):
            self.add_on_set_parameters_callback(self._check_parameter_set)
            self.add_post_set_parameters_callback(self._apply_parameter_set)
            self._param_callbacks_added = True
        return values

    def on_parameters_changed(self, changes: dict[str, Any]) -> None:
        """Override to apply live parameters; called after a run-time set succeeded, with {name: new value}."""

    def _check_parameter_set(self, params: list[Parameter]) -> SetParametersResult:
        # declared ones were checked by rclpy against their descriptor already (type, range, read-only)
        for p in params:
            if p.name not in self._param_specs and p.name not in self._declaring:
                return SetParametersResult(successful=False, reason=(
                    f"{p.name} is not a run-time parameter of {self.get_name()}: it is read once at start-up "
                    f"(set it in the params file or with -p {p.name}:=VALUE and restart the node)"))
        return SetParametersResult(successful=True)

    def _apply_parameter_set(self, params: list[Parameter]) -> None:
        changes = {p.name: p.value for p in params if p.name in self._param_specs and p.name not in self._declaring}
        if not changes:
            return
        for name, value in changes.items():
            _nested_set(self.params, name, value)
        try:
            self.on_parameters_changed(changes)
        except Exception:  # noqa: BLE001 - a failed apply is logged; the node keeps running
            self.get_logger().error(f"applying {changes} failed:\n{traceback.format_exc()}")
            return
        self.get_logger().info(f"parameters changed at run time: {changes}")

    def _on_health(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        ok, msg = self.health()
        res.success, res.message = ok, msg
        return res

    def health(self) -> tuple[bool, str]:
        """Override to report readiness; the orchestrator waits for success."""
        return True, "ready"

    # -- JSON I/O -------------------------------------------------------------------------------------------
    def json_publisher(self, topic: str, schema: str, latched: bool = False) -> JsonPublisher:
        return JsonPublisher(self, topic, schema, QOS_LATCHED if latched else QOS_DEFAULT)

    def json_subscription(
        self, topic: str, schema: str, callback: Callable[[dict[str, Any]], None], latched: bool = False,
        limits: PayloadLimits = DEFAULT_LIMITS,
    ) -> Any:
        def on_msg(msg: String) -> None:
            try:
                payload = parse_json(msg.data, schema, limits)
            except SchemaError as e:
                self.get_logger().warning(f"dropped invalid message on {topic} ({e.code}): {_short(e)}",
                                          throttle_duration_sec=2.0)
                return
            try:
                callback(payload)
            except Exception:  # noqa: BLE001 - a bad message must never kill the node
                self.get_logger().error(f"callback for {topic} failed:\n{traceback.format_exc()}")

        qos = QOS_LATCHED if latched else QOS_DEFAULT
        return self.create_subscription(String, topic, on_msg, qos, callback_group=self.cb_group)

    def json_service(
        self,
        name: str,
        request_schema: str,
        handler: Callable[[dict[str, Any]], dict[str, Any] | None],
        response_schema: str | None = None,
        limits: PayloadLimits = DEFAULT_LIMITS,
        callback_group: Any = None,
    ) -> Any:
        """A JSON service: the request is checked against `limits` (size, depth, finite numbers) and its schema, the
        handler's dict is the reply (ok: true added). A handler refuses input by raising JsonServiceError or
        InvalidInput (m2s_ros.core.validate / paths: its code is the reply's code). `callback_group` (default the
        node's reentrant one): a mutually exclusive group queues calls that would only wait on a lock, so they do
        not hold the executor's threads while subscriptions starve."""

        replies = _Replies()

        def on_call(request: Any, response: Any) -> Any:
            key, text = take_request_key(request.load_namespace, limits)
            if key is None:
                return answer(text, response)
            first, ready, slot = replies.claim(key)
            if first:
                try:
                    answer(text, response)
                finally:
                    slot[:] = [response.message, response.success]
                    ready.set()
            elif ready.is_set() and slot:  # a copy of a request answered already: the same reply
                response.message, response.success = slot
                self.get_logger().debug(f"{name}: a resent request answered with its first reply")
            else:  # being answered: never hold an executor thread for it (copies would block the node); the
                # client waits on for the first copy's answer
                response.message, response.success = IN_PROGRESS_REPLY, False
            return response

        def answer(text: str, response: Any) -> Any:
            t0 = time.monotonic()
            try:
                payload = parse_json(text, request_schema, limits)
                result = handler(payload) or {}
                result = {"ok": True, **result}
                if response_schema:
                    try:
                        validate(json.loads(dumps(result)), response_schema)
                    except SchemaError as e:  # the node's own reply is wrong: a bug, not a bad request
                        raise RuntimeError(f"reply does not match {response_schema}: {e}") from e
            except InvalidInput as e:  # SchemaError included: a refused request changed nothing
                self.get_logger().warning(f"{name}: refused request ({e.code}): {_short(e)}")
                result = error_reply(e.code, _short(e, 2000))
            except JsonServiceError as e:
                self.get_logger().warning(f"{name}: {_short(e, 2000)}")
                result = error_reply(e.code, _short(e.message, 8000))
            except Exception as e:  # noqa: BLE001 - answer, log, keep running
                self.get_logger().error(f"{name} failed:\n{_short(traceback.format_exc(), 20000)}")
                result = error_reply("internal", _short(f"{type(e).__name__}: {e}", 2000))
            try:
                response.message = dumps(result)
            except (TypeError, ValueError) as e:
                result = error_reply("internal", f"reply is not JSON serialisable: {e}")
                response.message = dumps(result)
            response.success = bool(result.get("ok", False))
            self.get_logger().debug(f"{name} answered in {1e3 * (time.monotonic() - t0):.1f} ms")
            return response

        return self.create_service(JSON_SRV, name, on_call, callback_group=callback_group or self.cb_group)

    def json_client(self, name: str) -> JsonClient:
        return JsonClient(self, name, self.cb_group)

    def call_service(self, srv_type: Any, name: str, request: Any, timeout: float = 10.0,
                     resend_s: float | None = None) -> Any:
        """Blocking call of a plain (non-JSON) service from inside a callback; raises JsonServiceError. `resend_s`:
        an idempotent request, sent again when unanswered (call_blocking)."""
        clients = self.__dict__.setdefault("_plain_clients", {})
        client = clients.get((srv_type, name))
        if client is None:
            client = clients[(srv_type, name)] = self.create_client(srv_type, name, callback_group=self.cb_group)
        return call_blocking(client, name, request, timeout, resend_s=resend_s)

    def close(self) -> None:
        """Override to release resources (called once on shutdown, before destroy_node)."""


def run_node(node_class: type[M2SNode], args: list[str] | None = None, num_threads: int = 4, **kwargs: Any) -> int:
    """The body of every node's main(): spin on a multi-threaded executor until Ctrl-C / SIGTERM."""
    rclpy.init(args=args)
    node: M2SNode | None = None
    rc = 0
    try:
        node = node_class(**kwargs)
        executor = MultiThreadedExecutor(num_threads=num_threads)
        executor.add_node(node)
        node.get_logger().info("up")
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001 - a node that cannot start says why, then exits non-zero
        traceback.print_exc()
        rc = 1
    finally:
        if node is not None:
            try:
                node.close()
            finally:
                node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return rc
