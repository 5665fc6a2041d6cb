"""`cell_sim`: the PyBullet cell (core: m2s_ros.core.sim.world.CellWorld) on ROS.

One physics thread steps the world at `physics_hz`, in real time or as fast as possible (`real_time`), applies the
newest arm commands before each step, and publishes the arm states (/sim/<arm>/joint_states), the ground-truth part
poses (/sim/part_poses) and the RGB-D camera (/camera/...). Services change the world (/sim/spawn, /sim/fasten...).
All PyBullet calls hold one lock: PyBullet is not thread-safe.

Parameters: PARAMS below (types, defaults, descriptions; `m2s param describe cell_sim NAME`); a `cell_sim:` section
in config/cell.yaml only overrides them. `state_save_s` and `gil_switch_interval` may change at run time.
"""
from __future__ import annotations

import collections
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from m2s_ros.core.drivers.sim import sim_topics
from scipy.spatial.transform import Rotation

from m2s_ros.core.geometry import invert, pose_from_json, pose_to_json
from m2s_ros.core.paths import PathGuard
from m2s_ros.core.sim.world import CellWorld, OffTarget, collision_mesh
from m2s_ros.core.validate import Workspace, check_ids, check_joint_positions, check_number, check_pose
from m2s_ros.ros.framework import QOS_DEFAULT, JsonServiceError, M2SNode, ParamSpec, run_node

# Reliable publishers match both reliable and best-effort subscribers (ros2 CLI habits, RealSense default).
QOS_STREAM = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
CAMERA_FRAME = "camera_color_optical_frame"
PART_POSES_HZ = 10.0
BEHIND_RESET_S = 0.25  # in real time, a stall longer than this is not caught up (sim time slips instead)

# Declared parameters (config/cell.yaml only overrides the defaults; `m2s param describe cell_sim NAME`). The
# physics clock, the camera and the state file are set up once at start-up; setting them at run time is refused.
PARAMS = (
    ParamSpec("physics_hz", 240.0, "physics steps per simulated second", range=(30.0, 2000.0)),
    ParamSpec("real_time", True, "step in real time (true) or as fast as possible (false)"),
    ParamSpec("state_rate_hz", 60.0, "rate of /sim/<arm>/joint_states (at most physics_hz)", range=(1.0, 1000.0)),
    ParamSpec("camera", True, "render and publish the RGB-D camera (/camera/...) at cell.camera.rate_hz"),
    ParamSpec("render_process", True, "render the camera in a process of its own, so physics keeps its pace"),
    ParamSpec("gui", False, "open the PyBullet GUI"),
    ParamSpec("state_file", "", "where the world is saved while it runs and restored from at start (a .json under "
              "the write roots; empty: cell_sim.world.json in the cell's run folder, if any)"),
    ParamSpec("state_save_s", 0.25, "s between saves of the world's state (when it changed); applies from the next "
              "save", range=(0.01, 60.0), live=True),
    ParamSpec("gil_switch_interval", 0.0005, "s, Python's GIL hand-over interval (sys.setswitchinterval): the physics "
              "thread keeps real time only if it gets the GIL soon after it wakes (Python's default is 5 ms)",
              range=(1e-5, 0.1), live=True),
)


class CellSimNode(M2SNode):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("cell_sim", **kwargs)
        p = self.declare_params(PARAMS)
        sys.setswitchinterval(p["gil_switch_interval"])
        self.physics_hz = p["physics_hz"]
        self.real_time = p["real_time"]
        self.state_rate_hz = p["state_rate_hz"]
        self.camera_enabled = p["camera"]
        self.state_save_s = p["state_save_s"]
        self.lock = threading.RLock()
        self.world = CellWorld(self.cell, gui=p["gui"], seed=self.cell.seed, physics_hz=self.physics_hz)
        # requests name meshes to read and PNGs to write: confined to the configured roots (read_roots, write_roots)
        self.guard = PathGuard.from_params(self.params)
        self.workspace = Workspace.from_config(self.cell.raw, self.cell.table_size)
        # crash-only: the world is saved while it runs and restored at start (state_file; default the cell's run
        # folder, so a restart within one bring-up gets the world back and a new bring-up starts empty)
        self.state_file = self._state_path(p["state_file"])
        self._saved_state: dict[str, Any] | None = None
        self._restore_world()
        self._pending: dict[str, tuple[list[float], list[float] | None]] = {}
        self._pending_gripper: dict[str, float] = {}
        self._cmd_lock = threading.Lock()
        self.overruns = 0
        self.render_ms = 0.0
        # (wall, sim) time over the last ~2 s of steps: the real-time factor
        self._rtf_window: collections.deque[tuple[float, float]] = collections.deque(maxlen=int(2 * self.physics_hz))

        self.state_pubs = {}
        for arm in self.cell.arms:
            t = sim_topics(arm)
            self.state_pubs[arm] = self.create_publisher(JointState, t["state"], QOS_STREAM)
            self.create_subscription(JointState, t["command"], lambda m, a=arm: self._on_command(a, m), QOS_DEFAULT,
                                     callback_group=self.cb_group)
            self.create_subscription(Float64, t["gripper"], lambda m, a=arm: self._on_gripper(a, m), QOS_DEFAULT,
                                     callback_group=self.cb_group)
        self.pub_rgb = self.create_publisher(Image, "/camera/color/image_raw", QOS_STREAM)
        self.pub_depth = self.create_publisher(Image, "/camera/depth/image_raw", QOS_STREAM)
        self.pub_info = self.create_publisher(CameraInfo, "/camera/color/camera_info", QOS_STREAM)
        self.pub_depth_info = self.create_publisher(CameraInfo, "/camera/depth/camera_info", QOS_STREAM)
        self.pub_seg = self.create_publisher(Image, "/sim/camera/segmentation", QOS_STREAM)
        self.pub_poses = self.json_publisher("/sim/part_poses", "sim_part_poses")

        self.json_service("/sim/spawn", "spawn_request", self._srv_spawn)
        self.json_service("/sim/reset", "sim_reset_request", self._srv_reset)
        self.json_service("/sim/fasten", "fasten_request", self._srv_fasten, response_schema="fasten_reply")
        self.json_service("/sim/set_design", "set_design_request", self._srv_set_design)
        self.json_service("/sim/unfasten", "unfasten_request", self._srv_unfasten)
        self.json_service("/sim/snapshot", "snapshot_request", self._srv_snapshot)
        self.json_service("/sim/set_joints", "set_joints_request", self._srv_set_joints)
        self.json_service("/sim/status", "empty_request", self._srv_status, response_schema="sim_status")
        self.create_service(Trigger, "/sim/clear", self._srv_clear, callback_group=self.cb_group)

        self.renderer = None
        if self.camera_enabled and p["render_process"]:
            from m2s_ros.core.sim.render import RenderProcess

            self.renderer = RenderProcess(self.cell)
        self._frame_queue: queue.Queue = queue.Queue()
        self._frame_busy = threading.Event()
        self._running = True
        self._cam_thread = threading.Thread(target=self._camera_loop, name="camera", daemon=True)
        self._cam_thread.start()
        self._t_wall0 = time.monotonic()
        self._thread = threading.Thread(target=self._physics_loop, name="physics", daemon=True)
        self._thread.start()
        if self.state_file is not None:
            self._saver = threading.Thread(target=self._save_loop, name="world-saver", daemon=True)
            self._saver.start()
        self.get_logger().info(
            f"physics {self.physics_hz:.0f} Hz ({'real time' if self.real_time else 'as fast as possible'}), "
            f"camera {self.cell.camera.width}x{self.cell.camera.height} at {self.cell.camera.rate_hz} Hz"
        )

    def on_parameters_changed(self, changes: dict[str, Any]) -> None:
        if "state_save_s" in changes:  # the saver reads it before each sleep
            self.state_save_s = float(changes["state_save_s"])
        if "gil_switch_interval" in changes:
            sys.setswitchinterval(float(changes["gil_switch_interval"]))

    # -- crash-only world ---------------------------------------------------------------------------------------
    def _state_path(self, explicit: str) -> Path | None:
        import os

        if explicit:
            return self.guard.check_write(explicit, suffixes=(".json",), what="state_file")
        run_dir = os.environ.get("M2S_CELL_RUN_DIR")
        return Path(run_dir) / "cell_sim.world.json" if run_dir else None

    def _design_file(self) -> Path | None:
        """Where the item's design is kept beside the world state: a restarted simulator judges as before."""
        return self.state_file.with_name(self.state_file.stem + ".design.json") if self.state_file else None

    def _restore_world(self) -> None:
        from m2s_ros.core.sim.persist import load_state, restore_world

        design = load_state(self._design_file()) if self.state_file is not None else None
        if design and design.get("parts"):
            try:
                self._srv_set_design(design)
                self.get_logger().warning(f"restored the design of {len(design['parts'])} parts")
            except Exception as e:  # noqa: BLE001 - a design that no longer loads: the executive sends it again
                self.get_logger().error(f"design not restored: {type(e).__name__}: {e}")
        state = load_state(self.state_file) if self.state_file is not None else None
        if not state:
            return
        with self.lock:
            problems = restore_world(self.world, state)
        self._saved_state = state
        self.get_logger().warning(
            f"restored the world from {self.state_file}: {len(self.world.parts)} parts"
            + (f"; not restored: {'; '.join(problems)}" if problems else ""))

    def save_world(self) -> None:
        """Write the world's state if it changed (cheap: a few PyBullet queries under the lock)."""
        from m2s_ros.core.sim.persist import same_world, save_state, world_state

        if self.state_file is None:
            return
        with self.lock:
            state = world_state(self.world)
        if not same_world(self._saved_state, state):
            save_state(self.state_file, state)
            self._saved_state = state

    def _save_loop(self) -> None:
        while self._running and self.context.ok():
            time.sleep(self.state_save_s)
            try:
                self.save_world()
            except Exception as e:  # noqa: BLE001 - a failed save is retried at the next period
                if self._running and self.context.ok():
                    self.get_logger().error(f"saving the world failed: {type(e).__name__}: {e}",
                                            throttle_duration_sec=10.0)

    # -- commands from the drivers ----------------------------------------------------------------------------
    def _on_command(self, arm: str, msg: JointState) -> None:
        names = self.cell.arms[arm].joint_names
        try:
            idx = [list(msg.name).index(n) for n in names] if msg.name else list(range(6))
            q = [float(msg.position[i]) for i in idx]
            dq = [float(msg.velocity[i]) for i in idx] if len(msg.velocity) == len(msg.position) else None
        except (ValueError, IndexError):
            self.get_logger().warning(f"{arm}: joint command needs {names}; got {list(msg.name)}")
            return
        if not np.all(np.isfinite(q)):
            self.get_logger().warning(f"{arm}: non-finite joint command dropped")
            return
        with self._cmd_lock:
            self._pending[arm] = (q, dq)

    def _on_gripper(self, arm: str, msg: Float64) -> None:
        if np.isfinite(msg.data):
            with self._cmd_lock:
                self._pending_gripper[arm] = float(np.clip(msg.data, 0.0, 1.0))

    def _apply_commands(self) -> None:
        with self._cmd_lock:
            cmds, grips = self._pending, self._pending_gripper
            self._pending, self._pending_gripper = {}, {}
        for arm, (q, dq) in cmds.items():
            self.world.set_joint_targets(arm, q, dq)
        for arm, f in grips.items():
            self.world.set_gripper(arm, f)

    # -- physics loop ---------------------------------------------------------------------------------------
    def _physics_loop(self) -> None:
        dt = 1.0 / self.physics_hz
        every_state = max(1, int(round(self.physics_hz / self.state_rate_hz)))
        every_poses = max(1, int(round(self.physics_hz / PART_POSES_HZ)))
        cam_period = 1.0 / self.cell.camera.rate_hz if self.cell.camera.rate_hz > 0 else float("inf")
        next_cam = time.monotonic() if self.real_time else 0.0  # wall clock in real time, else sim clock
        t_next = time.monotonic()
        while self._running and self.context.ok():
            try:
                with self.lock:
                    self._apply_commands()
                    self.world.step(1)
                    n = self.world.steps
                    if n % every_state == 0:
                        self._publish_states()
                    if n % every_poses == 0:
                        self._publish_poses()
                    self._rtf_window.append((time.monotonic(), self.world.sim_time))
                clock = time.monotonic() if self.real_time else self.world.sim_time
                if self.camera_enabled and clock >= next_cam and not self._frame_busy.is_set():
                    next_cam = max(next_cam + cam_period, clock)  # never a burst of frames after a stall
                    self._request_frame()
            except Exception as e:  # noqa: BLE001 - keep stepping; report
                if not self.context.ok():
                    break
                self.get_logger().error(f"physics step failed: {type(e).__name__}: {e}")
                time.sleep(0.01)
            if self.real_time:
                t_next += dt
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -BEHIND_RESET_S:
                    self.overruns += 1
                    t_next = time.monotonic()
            elif n % 64 == 0:
                time.sleep(0)  # let the executor threads run

    def _stamp(self) -> Any:
        return self.get_clock().now().to_msg()

    def _publish_states(self) -> None:
        stamp = self._stamp()
        for arm, pub in self.state_pubs.items():
            s = self.world.joint_states(arm)
            msg = JointState()
            msg.header.stamp = stamp
            msg.header.frame_id = f"{arm}_base"
            prefix = arm.split("_")[0]
            msg.name = self.cell.arms[arm].joint_names + [f"{prefix}_gripper"]
            msg.position = [float(v) for v in s.positions] + [float(s.gripper_fraction)]
            msg.velocity = [float(v) for v in s.velocities] + [0.0]
            msg.effort = [float(v) for v in s.efforts] + [0.0]
            pub.publish(msg)

    def _part_poses_json(self) -> dict[str, Any]:
        held = {a.hold_part: name for name, a in self.world.arms.items() if a.hold_part}
        parts = []
        for pid, part in self.world.parts.items():
            parts.append({"id": pid, "index": part.index, "pose": pose_to_json(self.world.part_pose(pid)),
                          "fastened_to": part.fastened_to, "held_by": held.get(pid)})
        return {"stamp": time.time(), "sim_time": self.world.sim_time, "parts": parts}

    def _publish_poses(self) -> None:
        self.pub_poses.publish(self._part_poses_json())

    def _request_frame(self) -> None:
        """Hand the scene to the render process (or render here when there is none) without blocking physics."""
        if self.renderer is None:
            self._publish_camera(None, self._stamp())
            return
        with self.lock:
            state = self.world.scene_state()
            stamp = self._stamp()  # a frame is stamped with the instant it shows, not when its render ended
        self._frame_busy.set()
        self._frame_queue.put((state, stamp))

    def _camera_loop(self) -> None:
        while self._running:
            item = self._frame_queue.get()
            if item is None:
                break
            try:
                self._publish_camera(*item)
            except Exception as e:  # noqa: BLE001 - a failed frame is logged, the next one is tried
                if self._running and self.context.ok():  # at shutdown the context goes first: not an error
                    self.get_logger().error(f"camera frame failed: {type(e).__name__}: {e}")
            finally:
                self._frame_busy.clear()

    def _publish_camera(self, state: dict[str, Any] | None, stamp: Any) -> None:
        t0 = time.monotonic()
        if state is None:
            with self.lock:
                rgb, depth, seg, K = self.world.render_camera()
        else:
            rgb, depth, seg, K = self.renderer.render(state)
            if self.cell.camera.depth_noise:
                with self.lock:  # the world's seeded stream: same seed, same noise
                    depth = self.world.add_depth_noise(depth)
        self.render_ms = 1e3 * (time.monotonic() - t0)
        h, w = depth.shape
        for pub, arr, enc, bpp in ((self.pub_rgb, rgb, "rgb8", 3), (self.pub_depth, depth, "32FC1", 4),
                                   (self.pub_seg, seg, "32SC1", 4)):
            msg = Image()
            msg.header.stamp = stamp
            msg.header.frame_id = CAMERA_FRAME
            msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step = h, w, enc, 0, w * bpp
            msg.data = np.ascontiguousarray(arr).tobytes()
            pub.publish(msg)
        info = camera_info(K, w, h)
        info.header.stamp = stamp
        self.pub_info.publish(info)
        self.pub_depth_info.publish(info)

    # -- services -------------------------------------------------------------------------------------------
    def _srv_spawn(self, req: dict[str, Any]) -> dict[str, Any]:
        ids = check_ids([p["id"] for p in req["parts"]], "parts[].id")
        for k, p in enumerate(req["parts"]):  # every check before the first part is added: all or nothing
            p["mesh"] = str(self.guard.check_read(p["mesh"], what=f"parts[{k}].mesh"))
            check_pose(p["pose"], f"parts[{k}].pose", self.workspace)
            if "mass" in p:
                check_number(p["mass"], f"parts[{k}].mass", 1e-6, 1e3)
            if "friction" in p:
                check_number(p["friction"], f"parts[{k}].friction", 0.0, 10.0)
        for p in req["parts"]:  # decompose (slow, cached) before taking the physics lock
            collision_mesh(p["mesh"], self.world.cache_dir)
        with self.lock:
            clash = [i for i in ids if i in self.world.parts]
            if clash:
                raise JsonServiceError("exists", f"parts already spawned: {clash}")
            indices = {}
            try:
                for p in req["parts"]:
                    if not Path(p["mesh"]).exists():
                        raise JsonServiceError("not_found", f"mesh {p['mesh']} not found")
                    T = pose_from_json(p["pose"])
                    indices[p["id"]] = self.world.spawn_part(
                        p["id"], p["mesh"], T, mass=p.get("mass"), friction=p.get("friction"),
                        static=bool(p.get("static", False)), color=p.get("color"),
                    )
            except (ValueError, FileNotFoundError) as e:
                for pid in indices:  # all or nothing
                    self.world.remove_part(pid)
                raise JsonServiceError("bad_request", str(e)) from e
            except JsonServiceError:
                for pid in indices:
                    self.world.remove_part(pid)
                raise
        return {"indices": indices}

    def _srv_clear(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        with self.lock:
            n = len(self.world.parts)
            self.world.clear()
        res.success, res.message = True, f"removed {n} parts"
        return res

    def _srv_reset(self, req: dict[str, Any]) -> dict[str, Any]:
        with self.lock:
            with self._cmd_lock:
                self._pending.clear()
                self._pending_gripper.clear()
            self.world.reset(req.get("seed"))
            self._rtf_window.clear()  # sim time restarts at 0
        return {"seed": self.world.seed}

    def _srv_fasten(self, req: dict[str, Any]) -> dict[str, Any]:
        """The world judges the insertion against the item's design (no target from the caller): fastened at the
        design pose, or refused `off_target` with the measured error and nothing fastened."""
        with self.lock:
            try:
                to_pose = self.world.part_pose(req["to"]) if req["to"] not in ("world", "table") else None
                judgement = self.world.fasten(req["part"], req["to"])
                pose = self.world.part_pose(req["part"])
            except OffTarget as e:
                self._log_refused(req["part"])
                raise JsonServiceError("off_target", str(e)) from e
            except (KeyError, ValueError) as e:
                raise JsonServiceError("bad_request", str(e).strip("'\"")) from e
        out: dict[str, Any] = {"part": req["part"], "to": req["to"], "pose": pose_to_json(pose)}
        if to_pose is not None:  # the part was pushed into it: the relation is what was fastened, not the world pose
            out["to_pose"] = pose_to_json(to_pose)
        if judgement is not None:
            out["design"] = judgement.to_json()
        return out

    def _log_refused(self, part: str) -> None:
        """The world's truth on a refusal, into this node's log only (for diagnosis; never sent to the executive,
        which must not judge by the simulator's poses): the part's pose and, held, its pose in the gripper."""
        T = self.world.part_pose(part)
        arm = next((n for n, a in self.world.arms.items() if a.hold_part == part), None)
        line = f"refused {part} at {np.round(T[:3, 3], 4).tolist()} rotvec " \
               f"{np.round(Rotation.from_matrix(T[:3, :3]).as_rotvec(), 4).tolist()}"
        if arm:
            T_tool_part = invert(self.world.tool_pose(arm)) @ T
            line += f"; in {arm}'s tool: {np.round(T_tool_part[:3, 3], 4).tolist()} rotvec " \
                    f"{np.round(Rotation.from_matrix(T_tool_part[:3, :3]).as_rotvec(), 4).tolist()}"
        self.get_logger().info(line)

    def _srv_set_design(self, req: dict[str, Any]) -> dict[str, Any]:
        """The item's design: parts in assembled pose, identical-part classes, connections, the capture range.
        Symmetries not given are found here from the meshes (outside the physics lock, but beside the physics
        thread: the executive sends its own)."""
        from m2s_ros.core.mesh import load_mesh
        from m2s_ros.core.sim.design import design_from_json

        if not req["parts"]:
            with self.lock:
                self.world.set_design(None)
            if self._design_file() is not None:
                self._design_file().unlink(missing_ok=True)
            return {"parts": 0}
        for k, p in enumerate(req["parts"]):
            p["mesh"] = str(self.guard.check_read(p["mesh"], what=f"parts[{k}].mesh"))
            if p.get("pose"):
                check_pose(p["pose"], f"parts[{k}].pose", max_offset=10.0)
            for m, S in enumerate(p.get("symmetries") or []):
                check_pose(S, f"parts[{k}].symmetries[{m}]", max_offset=10.0)
        check_ids([p["id"] for p in req["parts"]], "parts[].id")
        cap = req.get("capture") or {}
        if "position" in cap:
            check_number(cap["position"], "capture.position", 1e-4, 0.5)
        if "angle" in cap:
            check_number(cap["angle"], "capture.angle", 1e-4, float(np.pi))
        try:
            design, capture = design_from_json(req, load_mesh)
        except (ValueError, KeyError) as e:
            raise JsonServiceError("bad_request", str(e).strip("'\"")) from e
        with self.lock:
            self.world.set_design(design, capture)
        if self._design_file() is not None:  # crash-only: a restart must not fasten unjudged
            from m2s_ros.core.sim.persist import save_state

            save_state(self._design_file(), req)
        return {"parts": len(design.parts), "capture": capture.to_json(),
                "symmetries": {pid: len(d.symmetries) for pid, d in design.parts.items()}}

    def _srv_unfasten(self, req: dict[str, Any]) -> dict[str, Any]:
        with self.lock:
            try:
                self.world.unfasten(req["part"], req.get("to"))
            except (KeyError, ValueError) as e:
                raise JsonServiceError("bad_request", str(e).strip("'\"")) from e
        return {"part": req["part"]}

    def _srv_snapshot(self, req: dict[str, Any]) -> dict[str, Any]:
        import cv2

        path = self.guard.check_write(req["path"], suffixes=(".png",), what="snapshot")  # only under write_roots
        try:
            self.guard.make_parents(path)
            if self.renderer is None:
                with self.lock:
                    self.world.snapshot_png(path)
            else:  # render in the render process: physics keeps its pace
                with self.lock:
                    state = self.world.scene_state()
                rgb = self.renderer.render(state)[0]
                path.parent.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                    raise OSError(f"could not write {path}")
        except OSError as e:
            raise JsonServiceError("io_error", str(e)) from e
        return {"path": str(path)}

    def _srv_set_joints(self, req: dict[str, Any]) -> dict[str, Any]:
        lim = self.cell.limits  # refused before the lock: an arm is never teleported outside its limits
        q = check_joint_positions(req["positions"], lim.lower, lim.upper, self.cell.arms[req["arm"]].joint_names)
        with self.lock:
            try:
                self.world.set_joints(req["arm"], q)
                if "gripper" in req:
                    self.world.set_gripper(req["arm"], float(req["gripper"]), teleport=True)
            except ValueError as e:
                raise JsonServiceError("bad_request", str(e)) from e
            with self._cmd_lock:  # a stale streamed command must not pull the arm back
                self._pending.pop(req["arm"], None)
        return {"arm": req["arm"]}

    def _srv_status(self, _req: dict[str, Any]) -> dict[str, Any]:
        with self.lock:
            win = list(self._rtf_window)
        rtf = (win[-1][1] - win[0][1]) / (win[-1][0] - win[0][0]) if len(win) > 1 and win[-1][0] > win[0][0] else 0.0
        with self.lock:
            held = {name: a.hold_part for name, a in self.world.arms.items() if a.hold_part}
            parts = list(self.world.parts)
            contacts = {name: self.world.arm_contacts(name) for name in self.world.arms}
        return {"sim_time": self.world.sim_time, "wall_time": time.monotonic() - self._t_wall0,
                "real_time_factor": float(rtf), "physics_hz": self.physics_hz, "real_time": self.real_time,
                "steps": int(self.world.steps), "overruns": int(self.overruns), "render_ms": float(self.render_ms),
                "parts": parts, "held": held, "contacts": contacts}

    def health(self) -> tuple[bool, str]:
        return (self._thread.is_alive(), "stepping" if self._thread.is_alive() else "physics thread died")

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2.0)
        self._frame_queue.put(None)
        self._cam_thread.join(timeout=2.0)
        if self.renderer is not None:
            self.renderer.close()
        with self.lock:
            self.world.close()


def camera_info(K: np.ndarray, width: int, height: int) -> CameraInfo:
    """CameraInfo of an undistorted pinhole camera (the simulated D435 colour stream)."""
    info = CameraInfo()
    info.header.frame_id = CAMERA_FRAME
    info.width, info.height = int(width), int(height)
    info.distortion_model = "plumb_bob"
    info.d = [0.0] * 5
    info.k = [float(v) for v in K.reshape(-1)]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.p = [float(K[0, 0]), 0.0, float(K[0, 2]), 0.0, 0.0, float(K[1, 1]), float(K[1, 2]), 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


def main(argv: list[str] | None = None) -> int:
    return run_node(CellSimNode, args=argv)


if __name__ == "__main__":
    sys.exit(main())
