"""`arm_driver` (run as `left_arm_driver` / `right_arm_driver`): one arm on ROS, backend `sim` or `xarm`.

Offers the same topics and services for both backends, so nothing upstream can tell sim from hardware:
/<arm>/joint_states (>= 50 Hz), /<arm>/status (JSON), /<arm>/joint_trajectory (in), /<arm>/execute (JSON service,
answers when done), /<arm>/gripper (SetBool, true = close), /<arm>/stop (Trigger). The control loop, validation
and tracking live in m2s_ros.core.drivers.

With backend `xarm` an unreachable or dropped arm does not end the node: the backend retries with backoff
(`xarm_retry_initial_s`, `xarm_retry_max_s`), /<arm>/status says `disconnected` with the address and what to check,
and health stays true (the node is in service; the arm is not), so the cell comes up and stays up.

Parameters: PARAMS below (types, defaults, descriptions; `m2s param describe left_arm_driver NAME`); config/cell.yaml's
driver sections only override them. `goal_tolerance`, `contact_torque`, `contact_error` and `gil_switch_interval` may change at run time.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any

import numpy as np
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from m2s_ros.core.drivers.base import ArmDriverBackend, DriverState, ErrorCode, JointReading
from m2s_ros.core.drivers.controller import ArmController
from m2s_ros.core.drivers.sim import SimBackend, sim_topics
from m2s_ros.core.drivers.trajectory_validation import TrajectoryRejected, trajectory_from_json, trajectory_from_lists
from m2s_ros.core.validate import check_number
from m2s_ros.ros.framework import QOS_DEFAULT, JsonServiceError, M2SNode, ParamSpec, run_node

# Reliable publishers match both reliable and best-effort subscribers (ros2 CLI habits, RealSense default).
QOS_STREAM = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
STATUS_HZ = 5.0
GRIPPER_SETTLE_S = 2.0

# Declared parameters (config/cell.yaml's left_arm_driver / right_arm_driver sections only override the defaults;
# `m2s param describe left_arm_driver NAME`). The arm, the backend and the control loop are set up at start-up.
PARAMS = (
    ParamSpec("arm", "left_arm", "the arm this driver runs (one of cell.arms.names)"),
    ParamSpec("backend", "sim", "sim (cell_sim's /sim/<arm>/... topics) or xarm (a UFactory xArm over its SDK)"),
    ParamSpec("control_hz", 100.0, "control loop rate", range=(10.0, 1000.0)),
    ParamSpec("state_hz", 60.0, "rate of /<arm>/joint_states", range=(1.0, 1000.0)),
    ParamSpec("goal_tolerance", 0.01, "rad, largest joint error at which an executed trajectory counts as arrived; "
              "applies from the next check", range=(1e-4, 0.5), live=True),
    ParamSpec("contact_torque", 15.0, "N m: a guarded execute (an insertion) stops and holds once a joint's torque has "
              "changed this much since it started, i.e. something resists it (backends that measure torques)",
              range=(0.01, 500.0), live=True),
    ParamSpec("contact_error", 0.003, "rad: a guarded execute on a backend without torques stops once the arm trails "
              "its reference by this much and hardly moves along it", range=(1e-4, 0.5), live=True),
    ParamSpec("gil_switch_interval", 0.0005, "s, Python's GIL hand-over interval (sys.setswitchinterval): the control "
              "thread must get the GIL soon after it wakes (Python's default is 5 ms)", range=(1e-5, 0.1), live=True),
    ParamSpec("xarm_ip", "", "backend xarm: the arm's controller address"),
    ParamSpec("xarm_retry_initial_s", 0.5, "backend xarm: s before the first reconnection try; it doubles up to "
              "xarm_retry_max_s", range=(0.01, 60.0)),
    ParamSpec("xarm_retry_max_s", 10.0, "backend xarm: longest s between reconnection tries", range=(0.01, 600.0)),
)


class RosSimTransport:
    """SimTransport over the /sim/<arm>/... topics that cell_sim serves."""

    def __init__(self, node: M2SNode, arm: str, joint_names: list[str]):
        t = sim_topics(arm)
        self.joint_names = joint_names
        self._cmd = node.create_publisher(JointState, t["command"], QOS_DEFAULT)
        self._grip = node.create_publisher(Float64, t["gripper"], QOS_DEFAULT)
        self._latest: JointReading | None = None
        self._lock = threading.Lock()
        node.create_subscription(JointState, t["state"], self._on_state, QOS_STREAM, callback_group=node.cb_group)

    def _on_state(self, msg: JointState) -> None:
        names = list(msg.name)
        try:
            idx = [names.index(n) for n in self.joint_names]
        except ValueError:
            return
        pos = np.array([msg.position[i] for i in idx])
        vel = np.array([msg.velocity[i] for i in idx]) if len(msg.velocity) == len(names) else np.zeros(6)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            return  # a broken reading must not become the controller's start
        grip = float(msg.position[-1]) if len(names) > 6 else 0.0
        eff = np.array([msg.effort[i] for i in idx]) if len(msg.effort) == len(names) else None
        if eff is not None and not np.all(np.isfinite(eff)):
            eff = None
        with self._lock:
            self._latest = JointReading(pos, vel, grip, time.monotonic(), efforts=eff)

    def send_command(self, positions: list[float], velocities: list[float]) -> None:
        msg = JointState()
        msg.name = self.joint_names
        msg.position = [float(v) for v in positions]
        msg.velocity = [float(v) for v in velocities]
        self._cmd.publish(msg)

    def send_gripper(self, fraction: float) -> None:
        self._grip.publish(Float64(data=float(fraction)))

    def latest_state(self) -> JointReading | None:
        with self._lock:
            return self._latest


def make_backend(node: M2SNode, kind: str, arm: str) -> ArmDriverBackend:
    """The backend named by the `backend` parameter; the xArm SDK is imported only for `xarm`."""
    names = node.cell.arms[arm].joint_names
    if kind == "sim":
        return SimBackend(names, node.cell.limits, RosSimTransport(node, arm, names))
    if kind == "xarm":
        from m2s_ros.core.drivers.xarm import XArmBackend

        p = node.params  # declared (PARAMS): typed, the defaults filled in
        return XArmBackend(names, node.cell.limits, p["xarm_ip"], reconnect=True,
                           retry_initial_s=p["xarm_retry_initial_s"], retry_max_s=p["xarm_retry_max_s"])
    raise ValueError(f"unknown backend {kind!r} (sim | xarm)")


class ArmDriverNode(M2SNode):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("arm_driver", **kwargs)
        p = self.declare_params(PARAMS)
        sys.setswitchinterval(p["gil_switch_interval"])
        self.arm = p["arm"]
        if self.arm not in self.cell.arms:
            raise ValueError(f"parameter arm={self.arm!r} is not one of {list(self.cell.arms)}")
        self.backend_kind = p["backend"]
        self.joint_names = self.cell.arms[self.arm].joint_names
        self.gripper_name = f"{self.arm.split('_')[0]}_gripper"
        backend = make_backend(self, self.backend_kind, self.arm)
        self.controller = ArmController(backend, self.cell.limits, p["control_hz"], goal_tolerance=p["goal_tolerance"],
                                        contact_error=p["contact_error"], contact_torque=p["contact_torque"])
        self._connected: bool | None = None  # last connection state logged
        self.controller.start(wait_state_s=0.0)  # state arrives once the executor spins

        a = f"/{self.arm}"
        self.pub_js = self.create_publisher(JointState, f"{a}/joint_states", QOS_STREAM)
        self.pub_status = self.json_publisher(f"{a}/status", "arm_status", latched=True)
        self.create_subscription(JointTrajectory, f"{a}/joint_trajectory", self._on_trajectory, QOS_DEFAULT,
                                 callback_group=self.cb_group)
        self.json_service(f"{a}/execute", "execute_request", self._srv_execute, response_schema="execute_result")
        self.create_service(SetBool, f"{a}/gripper", self._srv_gripper, callback_group=self.cb_group)
        self.create_service(Trigger, f"{a}/stop", self._srv_stop, callback_group=self.cb_group)
        self.create_timer(1.0 / p["state_hz"], self._publish_joint_states,
                          callback_group=self.cb_group)
        self.create_timer(1.0 / STATUS_HZ, self._publish_status, callback_group=self.cb_group)
        self.get_logger().info(f"{self.arm}: backend {self.backend_kind}, control {1 / self.controller.dt:.0f} Hz")

    def on_parameters_changed(self, changes: dict[str, Any]) -> None:
        if "goal_tolerance" in changes:  # read by the control loop at every arrival check
            self.controller.goal_tolerance = float(changes["goal_tolerance"])
        if "contact_error" in changes:
            self.controller.contact_error = float(changes["contact_error"])
        if "contact_torque" in changes:
            self.controller.contact_torque = float(changes["contact_torque"])
        if "gil_switch_interval" in changes:
            sys.setswitchinterval(float(changes["gil_switch_interval"]))

    # -- outputs --------------------------------------------------------------------------------------------
    def _publish_joint_states(self) -> None:
        r = self.controller.last_reading
        if r is None:
            return
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = self.joint_names + [self.gripper_name]
        closed = self.cell.limits.gripper_closed
        msg.position = [float(v) for v in r.positions] + [float(r.gripper * closed)]  # gripper: drive joint, rad
        msg.velocity = [float(v) for v in r.velocities] + [0.0]
        self.pub_js.publish(msg)

    def status_payload(self) -> dict[str, Any]:
        d = self.controller.status_json()
        r = self.controller.last_reading
        d.update({"arm": self.arm, "backend": self.backend_kind, "stamp": time.time()})
        if r is not None:
            d["gripper"] = float(r.gripper)
        st = self.controller.backend.status()  # the link and the E-stop come from the backend, as they are now
        if st.state == DriverState.DISCONNECTED:
            d["state"] = DriverState.DISCONNECTED.value
            d["error"] = {"code": ErrorCode.NOT_CONNECTED.value, "message": st.message}
        elif st.emergency_stop:
            d["error"] = {"code": ErrorCode.EMERGENCY_STOP.value, "message": st.message}
        return d

    def _publish_status(self) -> None:
        d = self.status_payload()
        connected = d["state"] != DriverState.DISCONNECTED.value
        if connected != self._connected and self.backend_kind != "sim":  # the sim's link is cell_sim's state
            log = self.get_logger()
            if connected:
                log.info(f"{self.arm}: arm connected ({self.backend_kind})")
            else:
                log.error(f"{self.arm}: {d['error']['message']}")
            self._connected = connected
        self.pub_status.publish(d)

    # -- inputs ---------------------------------------------------------------------------------------------
    def _on_trajectory(self, msg: JointTrajectory) -> None:
        try:
            traj = trajectory_from_lists(
                list(msg.joint_names),
                [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in msg.points],
                [list(p.positions) for p in msg.points],
                [list(p.velocities) for p in msg.points],
                [list(p.accelerations) for p in msg.points],
            )
            self.controller.submit(traj)
        except TrajectoryRejected as e:
            self.controller.message = f"refused trajectory: {e.reason}"
            self.get_logger().warning(f"refused trajectory on joint_trajectory: {e}")

    def _srv_execute(self, req: dict[str, Any]) -> dict[str, Any]:
        try:
            traj = trajectory_from_json(req["trajectory"])
            timeout = check_number(req["timeout"], "timeout", 1e-3, 3600.0) if "timeout" in req else None
            result = self.controller.execute(traj, timeout=timeout, guarded=bool(req.get("guarded", False)))
        except TrajectoryRejected as e:
            raise JsonServiceError(f"trajectory_{e.code}", e.reason) from e
        if not result.ok:
            code = "stopped" if result.stopped else "goal_not_reached"
            raise JsonServiceError(code, f"{result.message} (final error {result.final_error:.4f} rad, "
                                         f"max tracking error {result.max_tracking_error:.4f} rad)")
        return result.to_json()

    def _srv_gripper(self, req: SetBool.Request, res: SetBool.Response) -> SetBool.Response:
        target = 1.0 if req.data else 0.0
        try:
            self.controller.set_gripper(target)
        except Exception as e:  # noqa: BLE001 - answer with the reason
            res.success, res.message = False, f"{type(e).__name__}: {e}"
            return res
        # answer once the fingers stop moving (they stop early on a part), or after GRIPPER_SETTLE_S
        t0 = time.monotonic()
        last, still_since = None, None
        while time.monotonic() - t0 < GRIPPER_SETTLE_S:
            time.sleep(0.02)
            r = self.controller.last_reading
            g = r.gripper if r is not None else None
            if g is not None and last is not None and abs(g - last) < 1e-3 and time.monotonic() - t0 > 0.15:
                still_since = still_since or time.monotonic()
                if time.monotonic() - still_since > 0.1:
                    break
            else:
                still_since = None
            last = g
        r = self.controller.last_reading
        res.success = True
        res.message = f"gripper {'closed' if req.data else 'open'}" + (f" at {r.gripper:.3f}" if r else "")
        return res

    def _srv_stop(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        latency = self.controller.stop()
        res.success = True
        res.message = f"stopped within {1e3 * latency:.1f} ms (control period {1e3 * self.controller.dt:.1f} ms)"
        return res

    def health(self) -> tuple[bool, str]:
        st = self.controller.backend.status()
        if st.state == DriverState.DISCONNECTED and self.backend_kind == "xarm":
            return True, f"disconnected, retrying: {st.message}"  # the node serves; the arm is reported on status
        r = self.controller.last_reading
        if r is None:
            return False, "waiting for the arm's state"
        lim, tol = self.cell.limits, 0.05  # physics may overshoot a limit a little; beyond that the state is wrong
        out = np.flatnonzero((r.positions < lim.lower - tol) | (r.positions > lim.upper + tol))
        if out.size:
            i = int(out[0])
            return False, f"{self.joint_names[i]} at {r.positions[i]:.4g} rad is outside its limits"
        return True, self.controller.state.value

    def close(self) -> None:
        self.controller.shutdown()


def main(argv: list[str] | None = None) -> int:
    return run_node(ArmDriverNode, args=argv)


if __name__ == "__main__":
    sys.exit(main())
