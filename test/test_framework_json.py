"""Framework: JSON services and topics validate payloads, answer errors in one format, never die on bad input."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from std_msgs.msg import String

from m2s_ros.core.schemas import SchemaError, parse_json, validate
from m2s_ros.ros.client import RosClient
from m2s_ros.ros.framework import JsonServiceError, M2SNode, dumps
from m2s_ros.ros.testing import spun_node

DOMAIN = 30


class _EchoNode(M2SNode):
    def __init__(self, **kw):
        super().__init__("echo_test", **kw)
        self.received: list[dict] = []
        self.json_service("/echo_test/move", "joint_trajectory", self.on_move)
        self.json_subscription("/echo_test/in", "progress", self.received.append)
        self.pub = self.json_publisher("/echo_test/out", "progress", latched=True)
        self.asked = 0
        self.json_service("/echo_test/first_is_late", "joint_trajectory", self.on_first_is_late)

    def on_first_is_late(self, req: dict) -> dict:
        # the first request is answered after 3 s (as if it had been lost with a killed server), later ones at once
        self.asked += 1
        n = self.asked
        if n == 1:
            time.sleep(3.0)
        return {"answer": n}

    def on_move(self, req: dict) -> dict:
        if len(req["points"]) > 3:
            raise JsonServiceError("too_long", "at most 3 points")
        if req["joint_names"] == ["boom"]:
            raise RuntimeError("handler bug")
        return {"n": len(req["points"]), "first": np.asarray(req["points"][0]["positions"])}


@pytest.fixture(scope="module")
def echo():
    with spun_node(lambda ctx: _EchoNode(context=ctx), DOMAIN) as node, RosClient(domain_id=DOMAIN) as client:
        yield node, client


def _traj(n: int, names=("j1",)) -> dict:
    return {"schema": "joint_trajectory", "joint_names": list(names),
            "points": [{"positions": [0.1 * i], "time_from_start": float(i)} for i in range(n)]}


def test_valid_request_gets_ok_reply_with_numpy_converted(echo):
    _node, client = echo
    rep = client.call_json("/echo_test/move", _traj(2))
    assert rep["ok"] is True and rep["n"] == 2 and rep["first"] == [0.0]


def test_malformed_json_is_refused_and_node_keeps_running(echo):
    _node, client = echo
    rep = client.call_json_raw("/echo_test/move", "{not json")
    assert rep["ok"] is False and rep["error"]["code"] == "bad_request"
    assert "malformed JSON" in rep["error"]["message"]
    rep = client.call_json_raw("/echo_test/move", json.dumps({"schema": "joint_trajectory", "points": []}))
    assert rep["error"]["code"] == "bad_request" and "joint_names" in rep["error"]["message"]
    assert client.call_json("/echo_test/move", _traj(1))["ok"]


def test_handler_errors_are_reported_not_fatal(echo):
    _node, client = echo
    with pytest.raises(JsonServiceError) as e:
        client.call_json("/echo_test/move", _traj(5))
    assert e.value.code == "too_long"
    rep = client.call_json("/echo_test/move", _traj(1, names=("boom",)), check=False)
    assert rep["error"]["code"] == "internal" and "handler bug" in rep["error"]["message"]
    assert client.call_json("/echo_test/move", _traj(1))["ok"]


def test_health_service_answers(echo):
    _node, client = echo
    assert client.call_trigger("/echo_test/health") == (True, "ready")


def test_invalid_topic_message_is_dropped_valid_one_delivered(echo):
    node, client = echo
    pub = client.publisher("/echo_test/in", String)
    deadline = time.monotonic() + 5
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    pub.publish(String(data="garbage"))
    pub.publish(String(data=json.dumps({"schema": "progress", "phase": "x"})))  # lacks message
    pub.publish(String(data=json.dumps({"schema": "progress", "phase": "pick", "message": "ok"})))
    deadline = time.monotonic() + 5
    while not node.received and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [m["phase"] for m in node.received] == ["pick"]


def test_latched_publisher_reaches_late_subscriber(echo):
    node, client = echo
    node.pub.publish({"phase": "done", "message": "finished"})
    from m2s_ros.ros.framework import QOS_LATCHED
    msg = client.wait_for_message("/echo_test/out", String, timeout=5, qos=QOS_LATCHED)
    assert msg is not None and json.loads(msg.data)["phase"] == "done"


def test_publisher_refuses_invalid_payload(echo):
    node, _ = echo
    with pytest.raises(SchemaError):
        node.pub.publish({"phase": 3, "message": "x"})


def test_schema_helpers():
    validate({"position": [0, 0, 0], "orientation": [0, 0, 0, 1]} | {"schema": "progress", "phase": "a",
             "message": "b"}, "progress")
    with pytest.raises(SchemaError, match="unknown schema"):
        validate({}, "no_such_schema")
    with pytest.raises(SchemaError, match="expected 'progress'"):
        parse_json(json.dumps({"schema": "joint_trajectory"}), "progress")
    with pytest.raises(ValueError):
        dumps({"x": float("nan")})


class _FlakyService:
    """A service whose middleware times out on the first `fails` responses, as rmw_fastrtps does for a client
    whose reply reader it has not matched yet (rclpy turns that into a RuntimeWarning and drops the response)."""

    srv_name = "/flaky"

    def __init__(self, fails: int):
        self.fails = fails
        self.sent: list = []

    def send_response(self, response, header) -> None:
        import warnings

        if self.fails > 0:
            self.fails -= 1
            warnings.warn("failed to send response (timeout): client will not receive response", RuntimeWarning)
            return
        self.sent.append((response, header))


class _Log:
    def __init__(self):
        self.errors: list[str] = []

    def error(self, msg: str) -> None:
        self.errors.append(msg)


def test_a_response_the_middleware_timed_out_on_is_sent_again() -> None:
    from m2s_ros.ros.framework import resend_on_timeout

    srv, log = _FlakyService(fails=3), _Log()
    resend_on_timeout(srv, log).send_response("answer", "hdr")
    assert srv.sent == [("answer", "hdr")] and srv.fails == 0 and not log.errors


def test_a_client_that_never_matches_is_logged_not_waited_on_forever() -> None:
    from m2s_ros.ros.framework import resend_on_timeout

    srv, log = _FlakyService(fails=10**6), _Log()
    t0 = time.monotonic()
    resend_on_timeout(srv, log, within_s=0.2).send_response("answer", "hdr")
    assert srv.sent == [] and time.monotonic() - t0 < 2.0
    assert len(log.errors) == 1 and "/flaky" in log.errors[0]


def test_every_service_of_a_node_resends_on_timeout(echo) -> None:
    node, _ = echo
    wrapped = {s.srv_name for s in node.services if s.send_response.__qualname__.startswith("resend_on_timeout")}
    assert {"/echo_test/move", "/echo_test/health", "echo_test/set_parameters"} <= wrapped


def test_a_params_file_is_parsed_once_by_rcl_and_read_from_the_parameters(monkeypatch) -> None:
    """With `--params-file` (as the orchestrator starts every node) the node takes its values from its ROS
    parameters, which rcl parsed; it does not read the file again, and the values are those of the file."""
    import rclpy
    from rclpy.context import Context

    from m2s_ros.core import cell_config
    from m2s_ros.ros import framework

    config = cell_config.default_config_path()
    expected = cell_config.load_params(config, "motion_planner")

    def refuse(*_a, **_k):
        raise AssertionError("the params file was parsed a second time")

    monkeypatch.setattr(framework, "load_params", refuse)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN, args=["x", "--ros-args", "--params-file", str(config)])
    try:
        node = M2SNode("motion_planner", context=ctx)
        try:
            # rcl's YAML and PyYAML agree on every value: the `/**` section merged with the node's own
            assert json.loads(dumps(node.params)) == json.loads(dumps(expected))
            assert np.array_equal(node.cell.table_size, cell_config.CellConfig.from_params(expected).table_size)
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_a_resent_request_to_a_slow_server_is_answered_once_from_its_first_copy(echo) -> None:
    """The client sends an unanswered request again (a server killed with it would never answer); a server that is
    only slow answers every copy with the first one's reply and does the work once."""
    node, client = echo
    from m2s_ros.ros.framework import JsonClient

    c = JsonClient(client.node, "/echo_test/first_is_late", None)
    node.asked = 0
    with pytest.raises(JsonServiceError) as e:  # no resend: the late first answer is not waited for
        c.call(_traj(1), timeout=1.0)
    assert e.value.code == "timeout"
    time.sleep(2.5)
    node.asked = 0
    rep = c.call(_traj(1), timeout=10.0, resend_s=0.5)
    assert rep["answer"] == 1 and node.asked == 1 and c.resends >= 2
    # a new request (a new key) is new work
    assert c.call(_traj(1), timeout=10.0, resend_s=0.5)["answer"] == 2 and node.asked == 2


def test_a_wait_on_a_server_that_died_with_the_request_ends_server_lost(echo) -> None:
    """A motion is never sent twice; when its server is known dead, the wait ends at once, not at its timeout."""
    node, client = echo
    from m2s_ros.ros.framework import JsonClient

    c = JsonClient(client.node, "/echo_test/first_is_late", None)
    node.asked = 0
    t0 = time.monotonic()
    with pytest.raises(JsonServiceError) as e:
        c.call(_traj(1), timeout=30.0, abort=lambda: "echo died" if time.monotonic() - t0 > 0.5 else None)
    assert e.value.code == "server_lost" and "echo died" in e.value.message and time.monotonic() - t0 < 2.9
    time.sleep(3.0)
    node.asked = 1  # the late one is done: the next is answered at once, and an abort that never fires is no delay
    assert c.call(_traj(1), timeout=5.0, abort=lambda: None)["answer"] == 2


def test_the_request_key_is_taken_off_before_the_schema_and_one_reply_kept_per_key() -> None:
    from m2s_ros.ros.framework import REQUEST_KEY, _Replies, take_request_key

    key, text = take_request_key(json.dumps({REQUEST_KEY: "k1", **_traj(1)}))
    assert key == "k1" and REQUEST_KEY not in json.loads(text) and json.loads(text) == _traj(1)
    assert take_request_key(json.dumps(_traj(1)))[0] is None
    assert take_request_key('{"_request": 5}')[0] is None and take_request_key("{not json")[0] is None
    replies = _Replies(size=8)
    first, ready, slot = replies.claim("k1")
    assert first and not ready.is_set()
    slot[:] = ["reply", True]
    ready.set()
    again, ready2, slot2 = replies.claim("k1")
    assert not again and ready2.is_set() and slot2 == ["reply", True]
    for k in range(20):  # bounded: old keys go
        replies.claim(f"x{k}")
    assert len(replies._by_key) <= 8
