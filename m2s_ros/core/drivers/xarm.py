"""The `xarm` backend: a UFactory xArm6 through `xarm-python-sdk` (`XArmAPI`), imported only when used.

Servo mode (mode 1) streams one `set_servo_angle_j` per control cycle, in radians. The gripper's drive joint
(0 open .. 0.85 rad closed, as the URDF) maps linearly onto the SDK's position units (850 open .. 0 closed).
Not runnable against hardware here: tests drive the mapping with `XArmAPI(..., do_not_open=True)` or a fake.
"""
from __future__ import annotations

import logging
import time
from typing import Any, Callable

import numpy as np

from m2s_ros.core.cell_config import Limits
from m2s_ros.core.drivers.base import (ArmDriverBackend, BackendStatus, DriverError, DriverState, ErrorCode,
                                       JointReading)

log = logging.getLogger(__name__)

GRIPPER_PULSE_OPEN = 850.0  # SDK gripper position units when fully open
GRIPPER_PULSE_CLOSED = 0.0
MODE_SERVO = 1
STATE_READY, STATE_STOP = 0, 4


def gripper_rad_to_pulse(rad: float, closed_rad: float = 0.85) -> float:
    """Drive-joint angle (0 open .. closed_rad) -> SDK position (850 open .. 0 closed)."""
    frac = float(np.clip(rad / closed_rad, 0.0, 1.0))
    return GRIPPER_PULSE_OPEN + frac * (GRIPPER_PULSE_CLOSED - GRIPPER_PULSE_OPEN)


def gripper_pulse_to_rad(pulse: float, closed_rad: float = 0.85) -> float:
    frac = (float(pulse) - GRIPPER_PULSE_OPEN) / (GRIPPER_PULSE_CLOSED - GRIPPER_PULSE_OPEN)
    return float(np.clip(frac, 0.0, 1.0)) * closed_rad


def _default_api_factory() -> Callable[..., Any]:
    try:
        from xarm.wrapper import XArmAPI  # type: ignore
    except ImportError as e:  # only this backend needs the SDK
        raise DriverError(ErrorCode.NOT_CONNECTED,
                          "backend 'xarm' needs xarm-python-sdk (pip install xarm-python-sdk)") from e
    return XArmAPI


class XArmBackend(ArmDriverBackend):
    def __init__(
        self,
        joint_names: list[str],
        limits: Limits,
        ip: str,
        api_factory: Callable[..., Any] | None = None,
        gripper_speed: float = 3000.0,
        gripper_read_every: int = 5,
    ):
        super().__init__(joint_names)
        self.limits = limits
        self.ip = ip
        self._factory = api_factory
        self.gripper_speed = gripper_speed
        self.gripper_read_every = max(1, int(gripper_read_every))
        self.api: Any = None
        self._stopped = False
        self._fault = ""
        self._reads = 0
        self._gripper_frac = 0.0

    # -- helpers --------------------------------------------------------------------------------------------
    def _check(self, code: Any, what: str) -> None:
        c = code[0] if isinstance(code, (tuple, list)) else code
        if c != 0:
            err, warn = getattr(self.api, "error_code", "?"), getattr(self.api, "warn_code", "?")
            raise DriverError(ErrorCode.COMMAND_FAILED, f"{what} returned code {c} (error {err}, warn {warn})")

    def _require(self) -> Any:
        if self.api is None or not getattr(self.api, "connected", False):
            raise DriverError(ErrorCode.NOT_CONNECTED, f"xArm at {self.ip} is not connected")
        return self.api

    # -- interface ------------------------------------------------------------------------------------------
    def connect(self) -> None:
        factory = self._factory or _default_api_factory()
        self.api = factory(self.ip, is_radian=True)
        api = self._require()
        api.clean_warn()
        api.clean_error()
        self._check(api.motion_enable(enable=True), "motion_enable")
        self._check(api.set_mode(MODE_SERVO), "set_mode(1)")
        self._check(api.set_state(STATE_READY), "set_state(0)")
        try:
            self._check(api.set_gripper_mode(0), "set_gripper_mode(0)")
            self._check(api.set_gripper_enable(True), "set_gripper_enable")
        except DriverError as e:  # an arm without a gripper still moves
            log.warning("gripper unavailable: %s", e)
        log.info("xArm at %s ready (servo mode)", self.ip)

    def disconnect(self) -> None:
        if self.api is not None:
            try:
                self.api.disconnect()
            finally:
                self.api = None

    def read_state(self) -> JointReading | None:
        if self.api is None or not getattr(self.api, "connected", False):
            return None
        code, states = self.api.get_joint_states(is_radian=True)
        if code != 0:
            return None
        pos = np.asarray(states[0][:6], float)
        vel = np.asarray(states[1][:6], float)
        self._reads += 1
        if self._reads % self.gripper_read_every == 1 or self.gripper_read_every == 1:
            gcode, pulse = self.api.get_gripper_position()
            if gcode == 0 and pulse is not None:
                closed = self.limits.gripper_closed
                self._gripper_frac = gripper_pulse_to_rad(pulse, closed) / closed
        return JointReading(pos, vel, self._gripper_frac, time.monotonic())

    def send_joint_setpoint(self, positions: np.ndarray, velocities: np.ndarray | None = None) -> np.ndarray:
        api = self._require()
        q = np.clip(np.asarray(positions, float), self.limits.lower, self.limits.upper)
        self._check(api.set_servo_angle_j(angles=q.tolist(), is_radian=True), "set_servo_angle_j")
        return q

    def set_gripper(self, fraction: float) -> float:
        api = self._require()
        f = float(np.clip(fraction, 0.0, 1.0))
        pulse = gripper_rad_to_pulse(f * self.limits.gripper_closed, self.limits.gripper_closed)
        self._check(api.set_gripper_position(pulse, wait=False, speed=self.gripper_speed), "set_gripper_position")
        return f

    def stop(self) -> None:
        """Stop motion now (state 4); `resume` re-enters servo mode."""
        api = self._require()
        self._check(api.set_state(STATE_STOP), "set_state(4)")
        self._stopped = True

    def resume(self) -> None:
        api = self._require()
        self._check(api.set_mode(MODE_SERVO), "set_mode(1)")
        self._check(api.set_state(STATE_READY), "set_state(0)")
        self._stopped = False

    def emergency_stop(self) -> None:
        """The controller's emergency stop (needs motion_enable + set_state(0) from an operator afterwards)."""
        if self.api is not None:
            self.api.emergency_stop()
        self._stopped = True
        self._fault = "emergency stop"

    def status(self) -> BackendStatus:
        api = self.api
        if api is None or not getattr(api, "connected", False):
            return BackendStatus(DriverState.DISCONNECTED, ErrorCode.NOT_CONNECTED, f"xArm at {self.ip} not connected")
        err, warn = int(getattr(api, "error_code", 0) or 0), int(getattr(api, "warn_code", 0) or 0)
        if err:
            return BackendStatus(DriverState.ERROR, ErrorCode.HARDWARE, f"xArm controller error {err}", err, warn)
        if self._fault:
            return BackendStatus(DriverState.ERROR, ErrorCode.HARDWARE, self._fault, err, warn)
        return BackendStatus(DriverState.STOPPED if self._stopped else DriverState.IDLE, ErrorCode.OK, "", err, warn)
