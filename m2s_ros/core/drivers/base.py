"""The abstract arm driver backend: what the `arm_driver` node needs from a simulated or a real arm.

Backends talk radians and a gripper fraction (0 open .. 1 closed); joint order is the arm's `joint_names`.
"""
from __future__ import annotations

import abc
import enum
import time
from dataclasses import dataclass, field

import numpy as np


class DriverState(str, enum.Enum):
    DISCONNECTED = "disconnected"
    IDLE = "idle"
    MOVING = "moving"
    STOPPED = "stopped"
    ERROR = "error"


# Driver-level error codes (xArm controller codes are reported as they come, under "hw_error"/"hw_warn").
class ErrorCode(str, enum.Enum):
    OK = "ok"
    NOT_CONNECTED = "not_connected"
    NO_STATE = "no_state"  # no state received from the arm (sim not running, cable out)
    COMMAND_FAILED = "command_failed"
    HARDWARE = "hardware_error"
    EMERGENCY_STOP = "emergency_stop"  # reported on /<arm>/status; the controller loop treats it as HARDWARE
    STOPPED = "stopped"


class DriverError(RuntimeError):
    def __init__(self, code: ErrorCode, message: str):
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message


@dataclass
class JointReading:
    """One state sample: positions (rad), velocities (rad/s, zeros when unknown), gripper fraction, and the joint
    torques (N m) where the backend measures them (None otherwise)."""

    positions: np.ndarray
    velocities: np.ndarray
    gripper: float
    stamp: float = field(default_factory=time.monotonic)
    efforts: np.ndarray | None = None


@dataclass
class BackendStatus:
    state: DriverState
    error: ErrorCode = ErrorCode.OK
    message: str = ""
    hw_error: int = 0  # controller error code (xArm), 0 = none
    hw_warn: int = 0
    emergency_stop: bool = False  # an E-stop (button, IO or software) holds the arm


class ArmDriverBackend(abc.ABC):
    """One arm. `send_joint_setpoint` is called at the control rate with a jerk-limited setpoint."""

    def __init__(self, joint_names: list[str]):
        if len(joint_names) != 6:
            raise ValueError("an xArm6 has six joints")
        self.joint_names = list(joint_names)

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the connection and make the arm ready to follow setpoints; raises DriverError."""

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    @abc.abstractmethod
    def read_state(self) -> JointReading | None:
        """The newest state, or None when none has arrived yet."""

    @abc.abstractmethod
    def send_joint_setpoint(self, positions: np.ndarray, velocities: np.ndarray | None = None) -> np.ndarray:
        """Command one setpoint; returns what was actually sent (after any clipping)."""

    @abc.abstractmethod
    def set_gripper(self, fraction: float) -> float:
        """Command the gripper (0 open .. 1 closed); returns the fraction sent."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halt now: hold the present position (the controller stops streaming setpoints)."""

    @abc.abstractmethod
    def status(self) -> BackendStatus: ...

    def resume(self) -> None:
        """Make the arm follow setpoints again after `stop` (default: nothing to do)."""
