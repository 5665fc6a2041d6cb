"""The xarm backend's mapping onto the UFactory SDK, checked against a fake and the real SDK unopened."""
from __future__ import annotations

import numpy as np
import pytest

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.drivers.base import DriverError, DriverState, ErrorCode
from m2s_ros.core.drivers.xarm import XArmBackend, gripper_pulse_to_rad, gripper_rad_to_pulse

CELL = CellConfig.load()
NAMES = CELL.arms["left_arm"].joint_names


class FakeXArmAPI:
    """A stand-in for xarm.wrapper.XArmAPI: records calls, returns SDK-style codes. Not a simulator."""

    def __init__(self, port=None, is_radian=False, do_not_open=False, **kwargs):
        self.port = port
        self.is_radian = is_radian
        self.connected = True
        self.error_code = 0
        self.warn_code = 0
        self.calls: list[tuple] = []
        self.angles = [0.1, -0.2, -0.3, 0.4, 0.5, 0.6, 0.0]  # the SDK reports 7 axes for an xArm6
        self.gripper_pos = 850.0
        self.fail_servo = False

    def _rec(self, name, *a, **k):
        self.calls.append((name, a, k))
        return 0

    def clean_warn(self):
        return self._rec("clean_warn")

    def clean_error(self):
        return self._rec("clean_error")

    def motion_enable(self, enable=True, servo_id=None):
        return self._rec("motion_enable", enable=enable)

    def set_mode(self, mode=0, detection_param=0):
        return self._rec("set_mode", mode)

    def set_state(self, state=0):
        return self._rec("set_state", state)

    def set_gripper_mode(self, mode, **kw):
        return self._rec("set_gripper_mode", mode)

    def set_gripper_enable(self, enable, **kw):
        return self._rec("set_gripper_enable", enable)

    def set_servo_angle_j(self, angles, speed=None, mvacc=None, mvtime=None, is_radian=None, **kw):
        self._rec("set_servo_angle_j", list(angles), is_radian=is_radian)
        return 1 if self.fail_servo else 0

    def get_joint_states(self, is_radian=None, num=3):
        return 0, [list(self.angles), [0.0] * 7, [0.0] * 7]

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **kw):
        self._rec("set_gripper_position", pos, wait=wait)
        self.gripper_pos = pos
        return 0

    def get_gripper_position(self, **kw):
        return 0, self.gripper_pos

    def emergency_stop(self):
        return self._rec("emergency_stop")

    def disconnect(self):
        self.connected = False
        return self._rec("disconnect")


@pytest.fixture()
def fake_backend():
    made: list[FakeXArmAPI] = []

    def factory(ip, **kw):
        made.append(FakeXArmAPI(ip, **kw))
        return made[-1]

    be = XArmBackend(NAMES, CELL.limits, "192.168.1.200", api_factory=factory, gripper_read_every=1)
    be.connect()
    return be, made[0]


def test_gripper_mapping_ends_and_round_trip():
    assert gripper_rad_to_pulse(0.0) == 850.0  # open
    assert gripper_rad_to_pulse(0.85) == 0.0  # closed
    assert gripper_rad_to_pulse(0.425) == pytest.approx(425.0)
    assert gripper_rad_to_pulse(2.0) == 0.0 and gripper_rad_to_pulse(-1.0) == 850.0  # clipped
    for r in np.linspace(0, 0.85, 11):
        assert gripper_pulse_to_rad(gripper_rad_to_pulse(r)) == pytest.approx(r)


def test_connect_sequence_enters_servo_mode(fake_backend):
    be, api = fake_backend
    names = [c[0] for c in api.calls]
    assert api.is_radian is True and api.port == "192.168.1.200"
    assert names.index("motion_enable") < names.index("set_mode") < names.index("set_state")
    assert ("set_mode", (1,), {}) in api.calls and ("set_state", (0,), {}) in api.calls


def test_setpoint_streams_radians_clipped_to_limits(fake_backend):
    be, api = fake_backend
    sent = be.send_joint_setpoint(np.array([0.1, 5.0, -0.5, 0.0, 0.2, 0.0]))
    name, args, kw = api.calls[-1]
    assert name == "set_servo_angle_j" and kw["is_radian"] is True
    assert args[0][1] == pytest.approx(CELL.limits.upper[1])  # clipped, what was sent is returned
    np.testing.assert_allclose(sent, args[0])


def test_read_state_six_joints_and_gripper(fake_backend):
    be, api = fake_backend
    api.gripper_pos = 0.0
    r = be.read_state()
    np.testing.assert_allclose(r.positions, api.angles[:6])
    assert r.gripper == pytest.approx(1.0)  # closed


def test_gripper_command_mapping(fake_backend):
    be, api = fake_backend
    be.set_gripper(1.0)
    assert api.calls[-1][0] == "set_gripper_position" and api.calls[-1][1][0] == pytest.approx(0.0)
    be.set_gripper(0.0)
    assert api.calls[-1][1][0] == pytest.approx(850.0)


def test_errors_are_reported(fake_backend):
    be, api = fake_backend
    api.fail_servo = True
    with pytest.raises(DriverError) as e:
        be.send_joint_setpoint(np.zeros(6))
    assert e.value.code == ErrorCode.COMMAND_FAILED
    api.error_code = 22
    st = be.status()
    assert st.state == DriverState.ERROR and st.error == ErrorCode.HARDWARE and st.hw_error == 22


def test_stop_resume_and_emergency_stop(fake_backend):
    be, api = fake_backend
    be.stop()
    assert api.calls[-1] == ("set_state", (4,), {}) and be.status().state == DriverState.STOPPED
    be.resume()
    assert api.calls[-2:] == [("set_mode", (1,), {}), ("set_state", (0,), {})]
    be.emergency_stop()
    assert api.calls[-1][0] == "emergency_stop" and be.status().error == ErrorCode.HARDWARE


def test_real_sdk_unopened_is_refused_cleanly():
    from xarm.wrapper import XArmAPI

    be = XArmBackend(NAMES, CELL.limits, "127.0.0.1",
                     api_factory=lambda ip, **kw: XArmAPI(ip, do_not_open=True, **kw))
    with pytest.raises(DriverError) as e:
        be.connect()
    assert e.value.code == ErrorCode.NOT_CONNECTED
    assert be.read_state() is None
    assert be.status().state == DriverState.DISCONNECTED
