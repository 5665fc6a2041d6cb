"""The driver's control loop (ROS-free): validates trajectories, tracks them jerk-limited at the control rate through
any `ArmDriverBackend`, stops within one cycle, and keeps tracking-error and loop-period statistics."""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from m2s_ros.core.cell_config import Limits
from m2s_ros.core.drivers.base import ArmDriverBackend, DriverState, ErrorCode, JointReading
from m2s_ros.core.drivers.tracking import JerkLimitedTracker
from m2s_ros.core.drivers.trajectory_validation import Trajectory, TrajectoryRejected, sample, validate_trajectory

log = logging.getLogger(__name__)

STALL_CYCLES = 5  # control cycles a guarded move must be held back before it counts as contact
GUARD_FRACTION = 0.35  # a guarded move watches for contact over its last 35 % of joint travel (an insertion's end)
CLOSE_CYCLES = 10  # without torques: a lag this many cycles old that the arm has not closed is contact
FAR_BEHIND = 3.0  # ... when the lag is this many times contact_error: beyond any free tracking of a slow guarded move


@dataclass
class ExecutionResult:
    ok: bool
    final_error: float  # max |q - goal| over joints when done, rad
    max_tracking_error: float  # max over the run of |q_measured - q_reference(time measured)|, rad
    duration: float  # wall seconds from start to done
    stopped: bool = False
    message: str = ""
    contact: bool = False  # a guarded move that stopped where something resisted it (ok: that is its purpose)

    def to_json(self) -> dict[str, Any]:
        return {"final_error": self.final_error, "max_tracking_error": self.max_tracking_error,
                "duration": self.duration, "stopped": self.stopped, "message": self.message, "contact": self.contact}


@dataclass
class _Job:
    traj: Trajectory
    start_q: np.ndarray
    done: threading.Event = field(default_factory=threading.Event)
    t0: float = 0.0
    max_err: float = 0.0
    settle_since: float | None = None
    result: ExecutionResult | None = None
    guarded: bool = False
    stalled: int = 0  # consecutive cycles a guarded move has been stalled
    start_lag: float = 0.0  # how far off its first point the arm started (the last move's residual)
    start_torque: np.ndarray | None = None  # joint torques at rest when it started (guarded moves)
    travel: float = 0.0  # largest joint travel of the move (guarded moves)
    lags: collections.deque = field(default_factory=lambda: collections.deque(maxlen=CLOSE_CYCLES + 1))


class ArmController:
    """Owns the backend; one thread runs the loop at `control_hz`."""

    def __init__(
        self,
        backend: ArmDriverBackend,
        limits: Limits,
        control_hz: float = 100.0,
        goal_tolerance: float = 0.01,
        settle_timeout: float = 2.0,
        start_tolerance: float = 0.05,
        contact_error: float = 0.003,
        contact_torque: float = 15.0,
    ):
        self.backend = backend
        self.limits = limits
        self.dt = 1.0 / float(control_hz)
        self.goal_tolerance = goal_tolerance
        self.settle_timeout = settle_timeout
        self.start_tolerance = start_tolerance
        self.contact_error = contact_error  # rad behind a reference it hardly follows: contact (no torques)
        self.contact_torque = contact_torque  # N m of change in a joint's torque: contact (backends with torques)
        self.tracker = JerkLimitedTracker(limits, self.dt)
        self._lock = threading.Lock()
        self._job: _Job | None = None
        self._stop_req = threading.Event()
        self._stop_ack = threading.Event()
        self._running = False
        self._thread: threading.Thread | None = None
        self.periods: collections.deque[float] = collections.deque(maxlen=2000)
        self.last_reading: JointReading | None = None
        self.state = DriverState.DISCONNECTED
        self.error = ErrorCode.OK
        self.message = ""
        self.last_result: ExecutionResult | None = None

    # -- lifecycle ------------------------------------------------------------------------------------------
    def start(self, wait_state_s: float = 10.0) -> None:
        self.backend.connect()
        t_end = time.monotonic() + wait_state_s
        while (r := self.backend.read_state()) is None and time.monotonic() < t_end:
            time.sleep(0.01)
        if r is not None:
            self.last_reading = r
            self.tracker.reset(r.positions)
            self.state = DriverState.IDLE
        else:  # normal at start-up: the state arrives once the node spins; the loop clears this
            self.state, self.error, self.message = DriverState.ERROR, ErrorCode.NO_STATE, "no state from the arm yet"
            log.info("waiting for the arm's first state")
        self._running = True
        self._thread = threading.Thread(target=self._loop, name="arm_control", daemon=True)
        self._thread.start()

    def shutdown(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._finish(False, "driver shut down", stopped=True)
        try:
            self.backend.disconnect()
        finally:
            self.state = DriverState.DISCONNECTED

    def _set_error(self, code: ErrorCode, message: str) -> None:
        self.state, self.error, self.message = DriverState.ERROR, code, message
        log.error("%s: %s", code.value, message)

    # -- commands -------------------------------------------------------------------------------------------
    def busy(self) -> bool:
        return self._job is not None

    def submit(self, traj: Trajectory, guarded: bool = False) -> _Job:
        """Validate against the present state and start; raises TrajectoryRejected (nothing moves). `guarded`: a
        move into contact (an insertion): where something resists it (`_stalled`), the arm holds where it is instead
        of pushing on (the result says `contact`)."""
        reading = self.backend.read_state()
        if reading is None:
            raise TrajectoryRejected("no_state", "no joint state from the arm: cannot check continuity")
        checked = validate_trajectory(traj, self.backend.joint_names, self.limits, reading.positions,
                                      self.start_tolerance)
        with self._lock:
            if self._job is not None:
                raise TrajectoryRejected("busy", "the arm is executing another trajectory")
            if self.state == DriverState.ERROR and self.error not in (ErrorCode.NO_STATE,):
                raise TrajectoryRejected("driver_error", f"driver in error: {self.message}")
            if self.state == DriverState.STOPPED:
                self.backend.resume()
            self.tracker.reset(reading.positions)
            job = _Job(checked, reading.positions.copy(), guarded=bool(guarded))
            if guarded:
                job.start_lag = float(np.max(np.abs(reading.positions - checked.positions[0])))
                job.start_torque = None if reading.efforts is None else np.asarray(reading.efforts, float).copy()
                job.travel = float(np.max(np.abs(checked.goal - checked.positions[0])))
            job.t0 = time.monotonic()
            self._job = job
            self.state, self.error, self.message = DriverState.MOVING, ErrorCode.OK, ""
        return job

    def execute(self, traj: Trajectory, timeout: float | None = None, guarded: bool = False) -> ExecutionResult:
        """Validate, run, and wait until done (or stopped); `guarded` as in `submit`, from rest."""
        if guarded:
            self._settle(traj.positions[0])
        job = self.submit(traj, guarded=guarded)
        limit = timeout if timeout is not None else traj.duration + self.settle_timeout + 5.0
        if not job.done.wait(limit):
            self.stop()
            job.done.wait(1.0)
        return job.result or ExecutionResult(False, float("nan"), job.max_err, limit, True, "timed out")

    def _settle(self, q0: np.ndarray, speed: float = 0.01) -> None:
        """Wait (at most settle_timeout) until the arm rests near `q0`: a guarded move reads its lag as contact, and
        the last move's settling would read as lag."""
        t_end = time.monotonic() + self.settle_timeout
        while time.monotonic() < t_end:
            r = self.last_reading
            if (r is not None and self._job is None and np.max(np.abs(r.velocities)) < speed
                    and np.max(np.abs(r.positions - q0)) < 0.5 * self.contact_error):
                return
            time.sleep(self.dt)

    def stop(self, timeout: float = 1.0) -> float:
        """Abort any motion and hold; returns seconds until the loop acted (at most about one cycle)."""
        t0 = time.monotonic()
        self._stop_ack.clear()
        self._stop_req.set()
        if self._running:
            self._stop_ack.wait(timeout)
        else:
            self._do_stop()
        return time.monotonic() - t0

    def set_gripper(self, fraction: float) -> float:
        return self.backend.set_gripper(float(np.clip(fraction, 0.0, 1.0)))

    # -- the loop -------------------------------------------------------------------------------------------
    def _do_stop(self) -> None:
        q = self.tracker.hold()
        try:
            self.backend.stop()
        finally:
            self._stop_req.clear()
            self._stop_ack.set()
        self._finish(False, "stopped", stopped=True)
        self.state = DriverState.STOPPED
        log.info("stopped, holding %s", np.round(q, 4).tolist())

    def _finish(self, ok: bool, message: str, stopped: bool = False, contact: bool = False) -> None:
        with self._lock:
            job, self._job = self._job, None
        if job is None:
            return
        r = self.last_reading
        err = float(np.max(np.abs(r.positions - job.traj.goal))) if r is not None else float("nan")
        job.result = ExecutionResult(ok, err, job.max_err, time.monotonic() - job.t0, stopped, message, contact)
        self.last_result = job.result
        if self.state == DriverState.MOVING:
            self.state = DriverState.IDLE
        job.done.set()

    def _loop(self) -> None:
        next_t = time.monotonic()
        last = None
        while self._running:
            now = time.monotonic()
            if last is not None:
                self.periods.append(now - last)
            last = now
            try:
                self._cycle(now)
            except Exception as e:  # noqa: BLE001 - the loop must survive a backend hiccup and report it
                self._set_error(ErrorCode.COMMAND_FAILED, f"{type(e).__name__}: {e}")
                self._finish(False, str(e))
            next_t += self.dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()  # overran: do not try to catch up with a burst

    def _cycle(self, now: float) -> None:
        reading = self.backend.read_state()
        st = self.backend.status()
        if reading is not None:
            self.last_reading = reading
        if self._stop_req.is_set():
            self._do_stop()
            return
        if reading is None or st.error == ErrorCode.NO_STATE:
            # streaming blind is never right: abort and wait for the state to come back
            if self._job is not None:
                self._finish(False, "lost the arm's state during execution")
            if self.state != DriverState.ERROR:
                self._set_error(ErrorCode.NO_STATE, st.message or "no state from the arm")
            return
        if self.state == DriverState.ERROR and self.error == ErrorCode.NO_STATE:
            self.state, self.error, self.message = DriverState.IDLE, ErrorCode.OK, ""
            self.tracker.reset(reading.positions)
            log.info("arm state received")
        if st.error == ErrorCode.HARDWARE and self.state != DriverState.ERROR:
            self._set_error(ErrorCode.HARDWARE, st.message)
            self._finish(False, st.message)
        job = self._job
        if job is None:
            return
        t = now - job.t0
        # the setpoint is where the arm should be one cycle from now: aim the tracker at the reference there
        q_ref, dq_ref = sample(job.traj, t + self.dt, job.start_q)
        q_set, dq_set, reached = self.tracker.update(q_ref, dq_ref)
        self.backend.send_joint_setpoint(q_set, dq_set)
        # tracking error: the measured position against the reference at the time it was measured
        q_then, dq_then = sample(job.traj, max(0.0, reading.stamp - job.t0), job.start_q)
        job.max_err = max(job.max_err, float(np.max(np.abs(reading.positions - q_then))))
        if job.guarded:
            hit, what = self._stalled(job, q_then, dq_then, reading)
            if hit:  # resisted: hold where it is (position control would otherwise press on at full force)
                self.tracker.reset(reading.positions)
                self.backend.send_joint_setpoint(reading.positions, np.zeros_like(reading.positions))
                self._finish(True, f"stopped on contact ({what})", contact=True)
                return
        if t >= job.traj.duration and reached:
            err = float(np.max(np.abs(reading.positions - job.traj.goal))) if reading is not None else np.inf
            if err <= self.goal_tolerance:
                self._finish(True, "goal reached")
                return
            job.settle_since = job.settle_since or now
            if now - job.settle_since > self.settle_timeout:
                if job.guarded:  # held short all along (met early, or too gently to read): hold there, not press on
                    self.tracker.reset(reading.positions)
                    self.backend.send_joint_setpoint(reading.positions, np.zeros_like(reading.positions))
                    self._finish(True, f"stopped on contact (held {err:.4f} rad short of the goal for "
                                       f"{self.settle_timeout:.1f} s)", contact=True)
                    return
                self._finish(False, f"goal not reached within {self.settle_timeout:.1f} s (error {err:.4f} rad)")

    def _stalled(self, job: _Job, q_ref: np.ndarray, dq_ref: np.ndarray, reading: JointReading) -> tuple[bool, str]:
        """Contact, for STALL_CYCLES: the arm is `contact_error` (plus what it started off by) behind its reference,
        and a joint's torque has changed by `contact_torque` since the move started from rest (slow, so its own
        dynamics change little); without torques, and hardly moving along its reference. Neither sign alone is
        contact: a loaded simulator trails every reference, a frozen one stalls, and torque readings spike. `q_ref`,
        `dq_ref`: the reference when `reading` was measured."""
        if np.max(np.abs(job.traj.goal - q_ref)) > GUARD_FRACTION * job.travel:
            job.stalled = 0
            job.lags.clear()  # the part meets its mate only near the goal (its grasp a few mm off)
            return False, ""
        lag = float(np.max(np.abs(reading.positions - q_ref)))
        behind = lag > self.contact_error + job.start_lag
        if job.start_torque is not None and reading.efforts is not None:
            d = float(np.max(np.abs(np.asarray(reading.efforts, float) - job.start_torque)))
            hit, what = behind and d > self.contact_torque, f"{lag:.4f} rad behind, joint torque changed {d:.1f} N m"
        else:
            dq = reading.velocities
            v2 = float(dq_ref @ dq_ref)
            held_back = float(dq @ dq_ref) < 0.25 * v2 if v2 > 1e-8 else float(np.max(np.abs(dq))) < 1e-3
            # pressed on a surface the arm chatters and its other joints give way, so velocities alone can miss
            # contact: far behind, and not closing that lag over CLOSE_CYCLES, is contact too
            job.lags.append(lag)
            far = lag > FAR_BEHIND * (self.contact_error + job.start_lag)
            not_closing = len(job.lags) == job.lags.maxlen and lag > job.lags[0] - 0.1 * self.contact_error
            hit, what = behind and (held_back or (far and not_closing)), f"{lag:.4f} rad behind"
        job.stalled = job.stalled + 1 if hit else 0
        return job.stalled >= STALL_CYCLES, what

    # -- reporting ------------------------------------------------------------------------------------------
    def loop_stats(self) -> dict[str, float]:
        """Control-loop period statistics over the recent cycles (seconds)."""
        per = np.array(self.periods)
        if len(per) < 2:
            return {"nominal": self.dt, "count": int(len(per))}
        dev = np.abs(per - self.dt)
        return {"nominal": self.dt, "count": int(len(per)), "mean": float(per.mean()), "std": float(per.std()),
                "jitter_p50": float(np.percentile(dev, 50)), "jitter_p95": float(np.percentile(dev, 95)),
                "jitter_p99": float(np.percentile(dev, 99)), "max": float(per.max())}

    def status_json(self) -> dict[str, Any]:
        st = self.backend.status()
        d: dict[str, Any] = {
            "state": self.state.value,
            "error": {"code": self.error.value, "message": self.message},
            "hw_error": int(st.hw_error),
            "hw_warn": int(st.hw_warn),
            "busy": self.busy(),
            "loop": self.loop_stats(),
        }
        if self.last_result is not None:
            d["last_result"] = self.last_result.to_json()
        return d
