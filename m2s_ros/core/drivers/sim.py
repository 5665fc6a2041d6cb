"""The `sim` backend: commands `cell_sim` through a small transport (ROS topics in the node, in-process for tests).

Topics (all under /sim/<arm>/, defined by this backend and served by `cell_sim`):
- `joint_command`  sensor_msgs/JointState in: position targets (and velocities) for the six joints, by name;
- `gripper_command` std_msgs/Float64 in: gripper fraction, 0 open .. 1 closed;
- `joint_states`   sensor_msgs/JointState out: the six joints plus `<prefix>_gripper` (fraction), at the sim's
  state rate.
"""
from __future__ import annotations

import threading
import time
from typing import Protocol

import numpy as np

from m2s_ros.core.cell_config import Limits
from m2s_ros.core.drivers.base import (ArmDriverBackend, BackendStatus, DriverError, DriverState, ErrorCode,
                                       JointReading)

STATE_TIMEOUT_S = 1.0  # no sim state for this long: the link is reported lost (0.5 s was passed by a sim stalled
# under a loaded 2-core test run, and an arm aborted mid-trajectory; the sim publishes at 60 Hz)


def sim_topics(arm: str) -> dict[str, str]:
    return {
        "command": f"/sim/{arm}/joint_command",
        "gripper": f"/sim/{arm}/gripper_command",
        "state": f"/sim/{arm}/joint_states",
    }


class SimTransport(Protocol):
    def send_command(self, positions: list[float], velocities: list[float]) -> None: ...

    def send_gripper(self, fraction: float) -> None: ...

    def latest_state(self) -> JointReading | None: ...


class SimBackend(ArmDriverBackend):
    def __init__(self, joint_names: list[str], limits: Limits, transport: SimTransport):
        super().__init__(joint_names)
        self.limits = limits
        self.transport = transport
        self._connected = False
        self._stopped = False
        self._last_sent: np.ndarray | None = None
        self._last_sent_t = 0.0

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def read_state(self) -> JointReading | None:
        return self.transport.latest_state()

    def send_joint_setpoint(self, positions: np.ndarray, velocities: np.ndarray | None = None) -> np.ndarray:
        if not self._connected:
            raise DriverError(ErrorCode.NOT_CONNECTED, "sim backend is not connected")
        q = np.clip(np.asarray(positions, float), self.limits.lower, self.limits.upper)
        dq = np.zeros(6) if velocities is None else np.clip(np.asarray(velocities, float), -self.limits.velocity,
                                                            self.limits.velocity)
        self.transport.send_command(q.tolist(), dq.tolist())
        self._last_sent, self._last_sent_t = q, time.monotonic()
        self._stopped = False
        return q

    def set_gripper(self, fraction: float) -> float:
        f = float(np.clip(fraction, 0.0, 1.0))
        self.transport.send_gripper(f)
        return f

    def stop(self) -> None:
        # hold where the arm was last commanded while it moves (the sim's position controller keeps it there);
        # when idle, where it is (it may have been teleported since the last command)
        r = self.transport.latest_state()
        recent = self._last_sent is not None and time.monotonic() - self._last_sent_t < 0.2
        hold = self._last_sent if recent else (r.positions if r is not None else None)
        if hold is not None:
            self.transport.send_command(hold.tolist(), [0.0] * 6)
        self._stopped = True

    def status(self) -> BackendStatus:
        if not self._connected:
            return BackendStatus(DriverState.DISCONNECTED, ErrorCode.NOT_CONNECTED, "not connected")
        r = self.transport.latest_state()
        if r is None or time.monotonic() - r.stamp > STATE_TIMEOUT_S:
            return BackendStatus(DriverState.ERROR, ErrorCode.NO_STATE, "no state from cell_sim")
        return BackendStatus(DriverState.STOPPED if self._stopped else DriverState.IDLE)


class WorldTransport:
    """In-process transport straight onto a `CellWorld` (tests, benchmarks). `lock` serialises PyBullet calls
    with whoever steps the world."""

    def __init__(self, world, arm: str, lock: threading.Lock | None = None):
        self.world = world
        self.arm = arm
        self.lock = lock or threading.Lock()

    def send_command(self, positions: list[float], velocities: list[float]) -> None:
        with self.lock:
            self.world.set_joint_targets(self.arm, positions, velocities)

    def send_gripper(self, fraction: float) -> None:
        with self.lock:
            self.world.set_gripper(self.arm, fraction)

    def latest_state(self) -> JointReading | None:
        with self.lock:
            s = self.world.joint_states(self.arm)
        return JointReading(s.positions, s.velocities, s.gripper_fraction, efforts=np.asarray(s.efforts, float))
