"""`motion_planner`: grasps, collision-free paths (OMPL RRT-Connect) and time-parameterised trajectories for either arm.

Services (JSON, msg_schemas/plan_*.json): /motion_planner/set_scene, plan_pick, plan_place, plan_move. A reply's
`segments` hold each trajectory once (JointTrajectory JSON, msg_schemas/joint_trajectory.json) with the gripper
actions between them, in execution order; failures are error replies whose code says what failed (no_grasp, no_ik,
start_in_collision, goal_in_collision, timeout, ...).
Subscriptions: /left_arm/joint_states, /right_arm/joint_states (the default start and the other arm's state),
/scene/parts (poses of known parts). Publishes the planned tool path as a MarkerArray on /motion_planner/path_markers.

A successful plan is registered as that arm's motion until it should have ended (+ motion_expiry_s): the other arm's
plans treat every configuration along it as an obstacle, so two independent motions may run at once.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import Point
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker, MarkerArray

from m2s_ros.core.geometry import invert, pose_to_json, transform_points
from m2s_ros.core.paths import PathGuard
from m2s_ros.core.planning.collision import mesh_pieces
from m2s_ros.core.planning.planner import Holding, MotionPlanner, PlanningScene, ScenePart
from m2s_ros.core.planning.trajectory import Trajectory
from m2s_ros.core.schemas import known_schemas
from m2s_ros.core.validate import (InvalidInput, Workspace, check_ids, check_joint_positions, check_points,
                                   check_pose, finite_array)
from m2s_ros.ros.framework import QOS_DEFAULT, QOS_SENSOR, JsonServiceError, M2SNode, ParamSpec, run_node


def _grip(close: bool) -> dict[str, Any]:
    return {"name": "close_gripper" if close else "open_gripper", "gripper": "close" if close else "open"}


# Declared parameters (config/cell.yaml overrides the defaults). The other keys of the node's `planning` section are
# read once by core/planning (its defaults live there); setting one at run time is refused with that reason.
PARAMS = (
    ParamSpec("planning.speed_scale", 1.0, "fraction of the joint velocity limits used by every trajectory "
              "(accelerations scale with its square); applies to the next plan", range=(0.05, 1.0), live=True),
    ParamSpec("motion_expiry_s", 1.0, "s a planned motion stays an obstacle for the other arm after its expected end",
              range=(0.0, 60.0), live=True),
    ParamSpec("planning.trajectory_dt", 0.02, "s between trajectory points", range=(0.001, 0.1)),
    ParamSpec("planning.checker", "coal", "collision checker: coal (pinocchio + coal) or pybullet (comparison)"),
    ParamSpec("marker_frame", "world", "frame of the planned tool path markers"),
)


class MotionPlannerNode(M2SNode):
    def __init__(self) -> None:
        super().__init__("motion_planner")
        p = self.declare_params(PARAMS)
        self.planner = MotionPlanner(self.cell, self.params.get("planning", {}))
        self.expiry = p["motion_expiry_s"]
        self.frame = p["marker_frame"]
        self.lock = threading.Lock()  # one plan at a time: the kinematic models hold shared scratch data
        # a scene names mesh files: read only under the configured roots; every pose inside the cell's workspace
        self.guard = PathGuard.from_params(self.params)
        self.workspace = Workspace.from_config(self.cell.raw, self.cell.table_size)
        self.parts: dict[str, ScenePart] = {}
        # which set_scene a plan was made in ("" before the first): a client that set a scene sees from a plan's
        # scene_id that this process restarted since, and its scene is gone
        self.scene_id = ""
        self._scenes_set = 0
        self.joints: dict[str, np.ndarray] = {a: c.home.copy() for a, c in self.cell.arms.items()}
        self.holding: dict[str, Holding] = {}
        self.grasped: dict[tuple[str, str], Holding] = {}  # (arm, part) -> grasp of the last pick plan
        self.motions: dict[str, tuple[np.ndarray, float]] = {}  # arm -> (path, monotonic end)
        for arm, cfg in self.cell.arms.items():
            self.create_subscription(JointState, f"/{arm}/joint_states",
                                     lambda msg, a=arm, names=cfg.joint_names: self._on_joints(a, names, msg),
                                     QOS_SENSOR, callback_group=self.cb_group)
        if "scene_parts" in known_schemas():
            self.json_subscription("/scene/parts", "scene_parts", self._on_scene_parts)
        self.markers = self.create_publisher(MarkerArray, "/motion_planner/path_markers", QOS_DEFAULT)
        # the planning services take turns on self.lock anyway; in one mutually exclusive group a queue of them holds
        # no executor thread, so the joint states keep coming (four waiting plans once left an arm's start state
        # seconds old, and its next trajectory was refused as discontinuous)
        plans = MutuallyExclusiveCallbackGroup()
        self.json_service("/motion_planner/set_scene", "plan_scene_request", self._srv_set_scene, callback_group=plans)
        self.json_service("/motion_planner/plan_pick", "plan_pick_request", self._srv_pick, response_schema="plan_result",
                          callback_group=plans)
        self.json_service("/motion_planner/plan_place", "plan_place_request", self._srv_place,
                          response_schema="plan_result", callback_group=plans)
        self.json_service("/motion_planner/plan_move", "plan_move_request", self._srv_move, response_schema="plan_result",
                          callback_group=plans)
        # the first plan imports toppra (and matplotlib with it) and trimesh and builds the arms' collision pieces:
        # 7 s alone, over 20 s beside a starting cell, so the executive's first move was resent. Done here, behind
        # the health check (which answers at once) and ahead of the first request (which waits on the lock)
        threading.Thread(target=self._warm_up, name="planner_warm_up", daemon=True).start()

    def _warm_up(self) -> None:
        t0 = time.monotonic()
        with self.lock:
            empty = PlanningScene({}, arm_states={a: c.home for a, c in self.cell.arms.items()})
            for arm, cfg in self.cell.arms.items():
                try:  # a short move in an empty world: every lazy model and import of a real plan
                    self.planner.plan_move(arm, empty, cfg.home, goal_joints=cfg.home + 0.05)
                except Exception as e:  # noqa: BLE001 - a warm-up that fails costs only the first plan its time
                    self.get_logger().warning(f"warm-up plan for {arm} failed: {type(e).__name__}: {e}")
        self.get_logger().info(f"planner warmed up in {time.monotonic() - t0:.1f} s")

    def on_parameters_changed(self, changes: dict[str, Any]) -> None:
        # no lock: a plan under way may take seconds; each trajectory reads the value once, so the change applies
        # from the next trajectory computed
        if "planning.speed_scale" in changes:
            self.planner.speed = float(changes["planning.speed_scale"])
        if "motion_expiry_s" in changes:
            self.expiry = float(changes["motion_expiry_s"])

    # -- state ----------------------------------------------------------------------------------------------------
    def _on_joints(self, arm: str, names: list[str], msg: JointState) -> None:
        try:
            idx = [list(msg.name).index(n) for n in names]
        except ValueError:
            return
        q = np.array([msg.position[i] for i in idx], float)
        if np.all(np.isfinite(q)):  # a NaN start would poison every plan of this arm
            self.joints[arm] = q

    def _on_scene_parts(self, payload: dict[str, Any]) -> None:
        poses = {}
        for p in payload.get("parts", []):
            try:  # a pose outside the cell would poison every later collision check: skip it, keep the rest
                poses[p["id"]] = check_pose(p.get("pose"), f"/scene/parts {str(p['id'])[:64]}", self.workspace)
            except InvalidInput as e:
                self.get_logger().warning(f"ignored a part pose on /scene/parts: {e}", throttle_duration_sec=5.0)
        with self.lock:
            for pid, T in poses.items():
                sp = self.parts.get(pid)
                if sp is not None and not any(h.part == pid for h in self.holding.values()):
                    sp.T_world_mesh = T

    def _mesh_vertices(self, part_id: str, k: int, m: dict[str, Any]) -> list[np.ndarray]:
        """The convex pieces of one scene mesh (inline vertices or a file under the read roots), checked finite and
        within 10 m of the mesh frame's origin."""
        where = f"{part_id[:64]} meshes[{k}]"
        if "vertices" in m:
            return [check_points(m["vertices"], f"{where}.vertices")]
        path = self.guard.check_read(m["path"], what=f"{where} mesh")
        try:
            pieces = list(mesh_pieces(str(path)))
        except Exception as e:  # noqa: BLE001 - any parser failure on a file is that file's fault
            raise JsonServiceError("bad_mesh", f"{where}: cannot read mesh {m['path']}: {type(e).__name__}: {e}") from e
        if not pieces or any(len(v) < 4 for v in pieces):
            raise JsonServiceError("bad_mesh", f"{where}: mesh {m['path']} has no solid piece (fewer than 4 vertices)")
        return [check_points(v, f"{where} mesh {m['path']}") for v in pieces]

    def _srv_set_scene(self, req: dict[str, Any]) -> dict[str, Any]:
        # every part is checked (ids, poses in the workspace, meshes readable and bounded) before the scene is
        # replaced: a refused request leaves the last good scene in place
        new = req["parts"]
        check_ids([p["id"] for p in new], "parts[].id")
        parts = {} if not req.get("merge") else dict(self.parts)
        for p in new:
            meshes = []
            for k, m in enumerate(p.get("meshes", [])):
                verts = self._mesh_vertices(p["id"], k, m)
                T = check_pose(m["pose"], f"{p['id'][:64]} meshes[{k}].pose", max_offset=5.0) if m.get("pose") \
                    else np.eye(4)
                meshes += [transform_points(T, v) for v in verts]
            points = check_points(p["points"], f"{p['id'][:64]}.points") if p.get("points") else None
            if not meshes and points is None:
                raise JsonServiceError("bad_request", f"part {p['id']} has neither meshes nor points")
            T_world = check_pose(p["pose"], f"{p['id'][:64]}.pose", self.workspace)
            parts[p["id"]] = ScenePart(p["id"], T_world, meshes, points, list(p.get("fastened_to", [])))
        holding: dict[str, Holding] = {}
        for arm, h in req.get("held", {}).items():  # {arm: part}: the grasp of this arm's last pick of it
            g = self.grasped.get((arm, h))
            if g is None and h in parts:
                # No pick planned here (e.g. this node restarted): the grasp from the arm's state and the pose.
                T_tool_mesh = np.linalg.inv(self.planner.kin[arm].fk(self.joints[arm])) @ parts[h].T_world_mesh
                g = Holding(h, T_tool_mesh, 0.04)
                self.get_logger().warning(f"{arm} holds {h}: no planned pick of it, grasp taken from its state")
            if g is None:
                raise JsonServiceError("unknown_part", f"{arm} holds {h}, which is not in the scene")
            holding[arm] = g
        with self.lock:
            self.parts = parts
            self.holding = holding
            self._scenes_set += 1
            self.scene_id = f"{os.getpid()}.{self._scenes_set}"
        return {"parts": sorted(parts), "held": {a: h.part for a, h in holding.items()}, "scene_id": self.scene_id}

    def _scene(self, arm: str, other_mode: str) -> PlanningScene:
        now = time.monotonic()
        motions = {}
        if other_mode != "state":
            motions = {a: path for a, (path, end) in self.motions.items() if a != arm and now < end}
        return PlanningScene(dict(self.parts), {a: q.copy() for a, q in self.joints.items()}, motions, dict(self.holding))

    def _q_start(self, arm: str, req: dict[str, Any]) -> np.ndarray:
        if not req.get("q_start"):
            return self.joints[arm].copy()
        lim = self.cell.limits
        return check_joint_positions(req["q_start"], lim.lower, lim.upper, self.cell.arms[arm].joint_names,
                                     name="q_start", tolerance=1e-3)

    def _register(self, arm: str, req: dict[str, Any], trajs: list[Trajectory]) -> None:
        if req.get("register", True):
            path = np.vstack([t.q for t in trajs])
            self.motions[arm] = (path, time.monotonic() + sum(t.duration for t in trajs) + self.expiry)
        self._publish_markers(arm, trajs)

    @staticmethod
    def _direction(req: dict[str, Any]) -> np.ndarray | None:
        if "insertion_dir" not in req:
            return None  # the planner's choice: down, else sideways towards the mating parts
        d = finite_array(req["insertion_dir"], "insertion_dir", (3,))
        if float(np.linalg.norm(d)) < 1e-6:
            raise InvalidInput("insertion_dir: a zero vector has no direction")
        return d

    # -- services -------------------------------------------------------------------------------------------------
    def _check_arm(self, arm: str) -> None:
        if arm not in self.cell.arms:
            raise JsonServiceError("unknown_arm", f"unknown arm {arm!r}")

    def _srv_pick(self, req: dict[str, Any]) -> dict[str, Any]:
        arm, part = req["arm"], req["part"]
        self._check_arm(arm)
        with self.lock:
            toward = []
            for k, t in enumerate(req.get("toward", [])):
                T = check_pose(t, f"toward[{k}]")  # malformed: a clear error
                try:  # a place outside the workspace is one no plan_place would take: not a hint
                    self.workspace.check_point(T[:3, 3], f"toward[{k}].position")
                    toward.append(T)
                except InvalidInput:
                    continue
            plan = self.planner.plan_pick(arm, part, self._scene(arm, req.get("other_arm", "motion")),
                                          self._q_start(arm, req), toward=toward or None)
            if not plan.ok:
                raise JsonServiceError(plan.reason, plan.message)
            self.grasped[(arm, part)] = Holding(part, plan.T_tool_mesh, plan.width)
            self._register(arm, req, [plan.approach, plan.grasp, plan.lift])
        names = self.cell.arms[arm].joint_names
        return {
            "schema": "plan_result", "arm": arm, "kind": "pick", "scene_id": self.scene_id,
            "segments": [_grip(False), self._seg("approach", plan.approach, names), self._seg("grasp", plan.grasp, names),
                         _grip(True), self._seg("lift", plan.lift, names)],
            "object_in_tool": {"part": part, "T_tool_mesh": pose_to_json(plan.T_tool_mesh), "width": plan.width},
            "held_pose": pose_to_json(self.planner.kin[arm].fk(plan.q_end) @ plan.T_tool_mesh),
            "grasp": {"pose": pose_to_json(plan.grasp_pose), "gripper_drive": plan.gripper_closed, "kind": plan.kind},
            "stats": _clean(plan.stats),
        }

    def _srv_place(self, req: dict[str, Any]) -> dict[str, Any]:
        arm = req["arm"]
        self._check_arm(arm)
        # the held part: given with its grasp (object_in_tool), or named (part), or what set_scene's held says
        obj = req.get("object_in_tool")
        part = obj["part"] if obj else req.get("part")
        with self.lock:
            held = None
            if obj:
                held = Holding(part, check_pose(obj["T_tool_mesh"], "object_in_tool.T_tool_mesh", max_offset=2.0),
                               float(obj.get("width", 0.04)))
            elif arm in self.holding and (part is None or self.holding[arm].part == part):
                held = self.holding[arm]
            elif part and (arm, part) in self.grasped:
                held = self.grasped[(arm, part)]
            if held is None or held.part not in self.parts:
                raise JsonServiceError("not_holding", f"{arm} holds no known part{f' {part}' if part else ''}")
            if req.get("seen_pose"):
                # the grasp as the camera saw it: the part's seen pose in the tool frame at the arm's joints now
                seen = check_pose(req["seen_pose"], "seen_pose", self.workspace)
                held = Holding(held.part, invert(self.planner.kin[arm].fk(self._q_start(arm, req))) @ seen, held.width)
            plan = self.planner.plan_place(arm, held, check_pose(req["target_pose"], "target_pose", self.workspace),
                                           self._scene(arm, req.get("other_arm", "motion")), self._q_start(arm, req),
                                           mating=req.get("mating", []), insertion_dir=self._direction(req),
                                           backoff=req.get("backoff"))
            if not plan.ok:
                raise JsonServiceError(plan.reason, plan.message)
            self._register(arm, req, [plan.carry, plan.insert, plan.retreat])
        names = self.cell.arms[arm].joint_names
        return {
            "schema": "plan_result", "arm": arm, "kind": "place", "scene_id": self.scene_id,
            "segments": [self._seg("carry", plan.carry, names), self._seg("insert", plan.insert, names), _grip(False),
                         self._seg("retreat", plan.retreat, names)],
            "stats": _clean(plan.stats),
            # the grasp this place was planned with (as seen in the hand, when seen_pose was given): a re-insertion
            # passes it back
            "object_in_tool": {"part": held.part, "T_tool_mesh": pose_to_json(held.T_tool_mesh), "width": held.width},
            "pre_insert_pose": pose_to_json(self.planner.kin[arm].fk(plan.carry.q[-1]) @ held.T_tool_mesh),
        }

    def _srv_move(self, req: dict[str, Any]) -> dict[str, Any]:
        arm = req["arm"]
        self._check_arm(arm)
        lim = self.cell.limits
        goal_joints = check_joint_positions(req["goal_joints"], lim.lower, lim.upper, self.cell.arms[arm].joint_names,
                                            name="goal_joints") if req.get("goal_joints") else None
        goal_pose = check_pose(req["goal_pose"], "goal_pose", self.workspace) if req.get("goal_pose") else None
        with self.lock:
            res = self.planner.plan_move(
                arm, self._scene(arm, req.get("other_arm", "motion")), self._q_start(arm, req),
                goal_joints=goal_joints, goal_pose=goal_pose)
            if not res.ok:
                raise JsonServiceError(res.reason, res.message)
            self._register(arm, req, [res.trajectory])
        names = self.cell.arms[arm].joint_names
        return {"schema": "plan_result", "arm": arm, "kind": "move", "scene_id": self.scene_id,
                "segments": [self._seg("move", res.trajectory, names)], "stats": _clean(res.stats)}

    @staticmethod
    def _seg(name: str, traj: Trajectory, names: list[str]) -> dict[str, Any]:
        return {"name": name, "trajectory": traj.to_json(names), "duration": traj.duration, "bound": traj.bound}

    # -- debugging view -------------------------------------------------------------------------------------------
    def _publish_markers(self, arm: str, trajs: list[Trajectory]) -> None:
        kin = self.planner.kin[arm]
        m = Marker()
        m.header.frame_id = self.frame
        m.header.stamp = self.get_clock().now().to_msg()
        m.ns = f"{arm}_tool_path"
        m.id = 0
        m.type = Marker.LINE_STRIP
        m.action = Marker.ADD
        m.scale.x = 0.005
        m.color.a = 1.0
        m.color.g = 0.8 if arm.startswith("left") else 0.2
        m.color.b = 0.2 if arm.startswith("left") else 0.8
        m.pose.orientation.w = 1.0
        for t in trajs:
            for q in t.q[:: max(1, len(t.q) // 50)]:
                p = kin.fk(q)[:3, 3]
                m.points.append(Point(x=float(p[0]), y=float(p[1]), z=float(p[2])))
        self.markers.publish(MarkerArray(markers=[m]))


def _clean(stats: dict[str, Any]) -> dict[str, Any]:
    return {k: float(v) if isinstance(v, (np.floating, float, int, np.integer)) else v for k, v in stats.items()}


def main(argv: list[str] | None = None) -> int:
    return run_node(MotionPlannerNode, args=argv)


if __name__ == "__main__":
    sys.exit(main())
