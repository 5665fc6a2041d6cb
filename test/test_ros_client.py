"""RosClient keeps answering while topics are read and services called in a tight loop (ros2/rclpy#1206 race)."""
from __future__ import annotations

import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from m2s_ros.ros.client import RosClient
from m2s_ros.ros.framework import QOS_LATCHED, QOS_SENSOR, M2SNode
from m2s_ros.ros.testing import spun_node

DOMAIN = 29


class _FastPublisher(M2SNode):
    """Joint states every 2 ms (like the drivers, faster) plus a latched string."""

    def __init__(self, **kw):
        super().__init__("fast_pub", **kw)
        self.pub = self.create_publisher(JointState, "/fast_pub/joint_states", QOS_SENSOR)
        self.latched = self.create_publisher(String, "/fast_pub/latched", QOS_LATCHED)
        self.latched.publish(String(data="hello"))
        self.create_timer(0.002, self._tick, callback_group=self.cb_group)

    def _tick(self) -> None:
        msg = JointState()
        msg.name, msg.position = ["j"], [1.0]
        self.pub.publish(msg)


@pytest.fixture(scope="module")
def fast():
    with spun_node(lambda ctx: _FastPublisher(context=ctx), DOMAIN), RosClient(domain_id=DOMAIN) as client:
        yield client


def test_reads_and_calls_in_a_loop_keep_getting_answers(fast):
    # with a subscription made and destroyed on the spun node per read, this stalled within ~100 rounds
    for i in range(200):
        assert fast.wait_for_message("/fast_pub/joint_states", JointState, timeout=3.0, qos=QOS_SENSOR) is not None, i
        assert fast.call_trigger("/fast_pub/health", timeout=3.0)[0], i


def test_latched_message_reaches_every_late_reader(fast):
    for _ in range(3):
        msg = fast.wait_for_message("/fast_pub/latched", String, timeout=5.0, qos=QOS_LATCHED)
        assert msg is not None and msg.data == "hello"


def test_silent_topic_times_out_with_none(fast):
    assert fast.wait_for_message("/fast_pub/nothing", String, timeout=0.3) is None
