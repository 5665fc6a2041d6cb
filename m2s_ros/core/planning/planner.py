"""`MotionPlanner`: picks, places and free moves for either arm, as checked, time-parameterised trajectories.

A pick: grasp candidates (grasps.py) ranked by reachability and clearance -> RRT-Connect to the pre-grasp ->
straight approach to the grasp -> (gripper closes) -> straight lift, with the part attached from then on.
A place: RRT-Connect carrying the part to a pre-place pose `preplace_distance` back along the insertion direction ->
straight insertion in which the held part may touch its mating parts (and the table when it rests on it) ->
(gripper opens) -> straight retreat. Each arm plans with the other arm as an obstacle: at its current state, or along
its registered planned motion (swept hulls of each link over it, `collision.other_arm_sweep`), so two motions may run
at once.

Failures come back as a result with `reason` (no_grasp, no_ik, start_in_collision, goal_in_collision, timeout,
no_straight_path, trajectory_limits, ...) and a message, never as an exception.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import invert, transform_points
from m2s_ros.core.planning.collision import (
    Body, CollisionScene, HeldPart, OtherArm, TABLE_ID, make_checker, table_body,
)
from m2s_ros.core.planning.grasps import Grasp, GraspSettings, grasp_candidates
from m2s_ros.core.planning.kinematics import ArmKinematics, gripper_drive_for_width
from m2s_ros.core.planning.rrt import PlannerSettings, path_length, path_valid, plan_joint_path
from m2s_ros.core.planning.trajectory import (
    Trajectory, check_limits, enforce_limits, segments_rest_to_rest, time_optimal,
)

log = logging.getLogger(__name__)


# -- the planner's view of the scene ---------------------------------------------------------------------------------
@dataclass
class ScenePart:
    id: str
    T_world_mesh: np.ndarray
    meshes: list = field(default_factory=list)  # paths or (N, 3) vertex arrays, mesh frame
    points: np.ndarray | None = None  # or a cloud in the mesh frame (perception)
    fastened_to: list[str] = field(default_factory=list)

    def body(self) -> Body:
        return Body(self.id, self.T_world_mesh, meshes=list(self.meshes), points=self.points)

    def world_points(self) -> np.ndarray:
        return transform_points(self.T_world_mesh, self.body().all_points())


@dataclass
class Holding:
    part: str
    T_tool_mesh: np.ndarray
    width: float


@dataclass
class PlanningScene:
    parts: dict[str, ScenePart] = field(default_factory=dict)
    arm_states: dict[str, np.ndarray] = field(default_factory=dict)
    arm_motions: dict[str, np.ndarray] = field(default_factory=dict)  # planned paths (K, 6) of arms now moving
    holding: dict[str, Holding] = field(default_factory=dict)  # arm -> what it holds

    def group(self, part_id: str) -> list[str]:
        """The part and everything fastened to it (transitively): a subassembly moves as one."""
        seen, todo = set(), [part_id]
        while todo:
            p = todo.pop()
            if p in seen or p not in self.parts:
                continue
            seen.add(p)
            todo += self.parts[p].fastened_to
            todo += [q for q, sp in self.parts.items() if p in sp.fastened_to]
        return sorted(seen)


# -- results ---------------------------------------------------------------------------------------------------------
@dataclass
class MotionResult:
    ok: bool
    reason: str = ""
    message: str = ""
    trajectory: Trajectory | None = None
    path: np.ndarray | None = None
    stats: dict = field(default_factory=dict)


@dataclass
class PickPlan:
    ok: bool
    reason: str = ""
    message: str = ""
    approach: Trajectory | None = None  # current -> pre-grasp (RRT-Connect)
    grasp: Trajectory | None = None  # pre-grasp -> grasp (straight)
    lift: Trajectory | None = None  # grasp -> lifted (straight, part attached)
    grasp_pose: np.ndarray | None = None  # T_world_tool at the grasp
    T_tool_mesh: np.ndarray | None = None
    width: float = 0.0
    gripper_closed: float = 0.0  # drive value holding the part
    kind: str = ""
    stats: dict = field(default_factory=dict)

    @property
    def q_end(self) -> np.ndarray | None:
        return None if self.lift is None else self.lift.q[-1]


@dataclass
class PlacePlan:
    ok: bool
    reason: str = ""
    message: str = ""
    carry: Trajectory | None = None  # current -> pre-place (RRT-Connect, part attached)
    insert: Trajectory | None = None  # pre-place -> target (straight, mating contact allowed)
    retreat: Trajectory | None = None  # after release, back along the approach
    stats: dict = field(default_factory=dict)

    @property
    def q_end(self) -> np.ndarray | None:
        return None if self.retreat is None else self.retreat.q[-1]


CLEAR_MARGIN = 0.02  # m: a pre-place pose clears its mates by this much (the carry's free motion ends there)


def _mates(scene: PlanningScene, mating: Sequence[str]) -> set[str]:
    """The mating parts and everything fastened to them, as far as the scene has them."""
    return {g for m in mating for g in (m, *scene.group(m)) if g in scene.parts}


def _corners(path: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Waypoints where the path changes direction (a straight path has two)."""
    keep = [0]
    for k in range(1, len(path) - 1):
        a, b = path[k] - path[keep[-1]], path[k + 1] - path[k]
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        if na < tol or nb < tol:
            continue
        if np.linalg.norm(a / na - b / nb) > 1e-4:
            keep.append(k)
    return path[keep + [len(path) - 1]]


class _Fail(Exception):
    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason, self.message = reason, message


class MotionPlanner:
    """Planning for the cell's arms; `checker` is "coal" (default) or "pybullet" (comparison)."""

    def __init__(self, cell: CellConfig, params: dict | None = None, *, checker: str = "coal") -> None:
        params = params or {}
        self.cell = cell
        self.limits = cell.limits
        self.kin = {a: ArmKinematics.for_cell(cell, a) for a in cell.arms}
        self.settings = PlannerSettings.from_params(params.get("rrt", {}))
        self.grasp_settings = GraspSettings.from_params(params.get("grasps", {}))
        self.checker_kind = params.get("checker", checker) if checker == "coal" else checker
        self.dt = float(params.get("trajectory_dt", 0.02))
        self.speed = float(params.get("speed_scale", 1.0))
        self.cart_step = float(params.get("cartesian_step", 0.005))
        self.max_joint_jump = float(params.get("max_joint_jump", 0.2))
        self.preplace = float(params.get("preplace_distance", 0.08))
        # m: a part that goes in beside its mates is aimed this far wide of them (0: at its target)
        self.beside_bias = float(params.get("beside_bias", 0.003))
        # tool speed cap on insertions (m/s, 0: none): slow enough for a guarded insertion to stop on contact
        self.insert_speed = float(params.get("insert_speed", 0.0))
        self.max_grasps = int(params.get("max_grasp_candidates", 4))
        self.ik_seeds = int(params.get("ik_seeds", 8))
        self.max_grasp_attempts = int(params.get("max_grasp_attempts", 24))
        # clearance kept from parts and the other arm on free motions (the arm lags its trajectory under load);
        # a free motion that cannot keep it is planned again without
        self.free_padding = float(params.get("free_padding", 0.02))
        self.table = table_body(cell.table_size)
        # parts table and board racks: static like the table and under its id (a board may touch its rack as it
        # is lifted out)
        self.fixtures = [Body(TABLE_ID, T, box=np.asarray(ext, float)) for T, ext in cell.fixture_boxes()]
        self.stats = {"checks": 0, "check_s": 0.0}

    # -- scene -> collision checker --------------------------------------------------------------------------------
    def _other_arms(self, arm: str, scene: PlanningScene) -> list[OtherArm]:
        out = []
        for other, kin in self.kin.items():
            if other == arm:
                continue
            motion = scene.arm_motions.get(other)
            qs = list(motion) if motion is not None and len(motion) else [scene.arm_states.get(other, kin.arm.home)]
            held = None
            h = scene.holding.get(other)
            if h is not None and h.part in scene.parts:
                held = HeldPart(self._group_body(scene, h.part), h.T_tool_mesh)
            out.append(OtherArm(kin, [np.asarray(q, float) for q in qs], gripper_drive_for_width(h.width, self.limits)
                                if h else self.limits.gripper_open, held))
        return out

    def _group_body(self, scene: PlanningScene, part_id: str) -> Body:
        """A body of the part and everything fastened to it, in the part's mesh frame."""
        base = scene.parts[part_id]
        meshes = []
        Tinv = invert(base.T_world_mesh)
        for pid in scene.group(part_id):
            sp = scene.parts[pid]
            T_rel = Tinv @ sp.T_world_mesh
            for vs in sp.body().vertex_sets() if sp.points is None else [sp.points]:
                meshes.append(transform_points(T_rel, vs))
        return Body(part_id, base.T_world_mesh, meshes=meshes)

    def _checker(self, arm: str, scene: PlanningScene, *, exclude: Sequence[str] = (), held: Holding | None = None,
                 gripper: float | None = None, allowed: set | None = None, padding: float = 0.0):
        carried = set(scene.group(held.part)) if held else set()
        bodies = [self.table, *self.fixtures] + [sp.body() for pid, sp in scene.parts.items()
                                 if pid not in exclude and pid not in carried and not self._held_by_other(arm, scene, pid)]
        cs = CollisionScene(
            bodies=bodies,
            held=HeldPart(self._group_body(scene, held.part), held.T_tool_mesh) if held else None,
            gripper=self.limits.gripper_open if gripper is None else gripper,
            other_arms=self._other_arms(arm, scene),
            allowed=allowed or set(),
        )
        kw = {"padding": padding} if padding > 0 and self.checker_kind == "coal" else {}  # pybullet: comparison only
        return make_checker(self.checker_kind, self.kin[arm], cs, **kw)

    def _touching(self, scene: PlanningScene, part_id: str, margin: float = 0.005) -> list[str]:
        """Parts whose bounding boxes come within `margin` of the part's (candidates for resting contact)."""
        group = scene.group(part_id)
        pts = np.vstack([scene.parts[p].world_points() for p in group])
        lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        out = []
        for pid, sp in scene.parts.items():
            if pid in group:
                continue
            q = sp.world_points()
            if np.all(q.max(axis=0) >= lo) and np.all(q.min(axis=0) <= hi):
                out.append(pid)
        return out

    def _held_by_other(self, arm: str, scene: PlanningScene, pid: str) -> bool:
        return any(a != arm and pid in scene.group(h.part) for a, h in scene.holding.items())

    def _count(self, checker) -> None:
        self.stats["checks"] += checker.n_checks
        self.stats["check_s"] += checker.check_time

    # -- building blocks -------------------------------------------------------------------------------------------
    def _ik(self, arm: str, T: np.ndarray, q_ref: np.ndarray, checker, seed: int = 0, n_seeds: int | None = None) -> np.ndarray:
        res = self.kin[arm].ik(T, q_ref, n_seeds=n_seeds or self.ik_seeds, seed=seed,
                               accept=lambda q: not checker.in_collision(q))
        if res.q is None:
            raise _Fail("no_ik" if res.reason == "no_ik" else "goal_in_collision",
                        "no IK solution" if res.reason == "no_ik" else "every IK solution is in collision")
        return res.q

    def _straight(self, arm: str, q0: np.ndarray, T0: np.ndarray, T1: np.ndarray, checker) -> np.ndarray:
        """Joint path following the tool's straight line T0 -> T1 (IK chained from q0), collision-checked."""
        kin = self.kin[arm]
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        n = max(2, int(np.ceil(dist / self.cart_step)) + 1)
        from scipy.spatial.transform import Rotation, Slerp

        slerp = Slerp([0, 1], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
        qs, q = [np.asarray(q0, float)], np.asarray(q0, float)
        for k in range(1, n):
            s = k / (n - 1)
            T = np.eye(4)
            T[:3, :3] = slerp([s]).as_matrix()[0]
            T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
            sol = kin.solve_local(T, q)
            if sol is None:
                raise _Fail("no_straight_path", f"IK lost the straight line at {s:.0%}")
            sol = kin.nearest_equivalent(sol, q)
            if np.max(np.abs(sol - q)) > self.max_joint_jump:
                raise _Fail("no_straight_path", f"joint jump on the straight line at {s:.0%}")
            qs.append(sol)
            q = sol
        path = np.asarray(qs)
        if not path_valid(lambda x: not checker.in_collision(x), path, self.settings.verify_resolution):
            raise _Fail("straight_path_in_collision", "the straight tool motion collides")
        return path

    def _trajectory(self, path: np.ndarray, checker, straight: bool = False, speed: float | None = None) -> Trajectory:
        """Time-optimal along the path when the smoothed spline stays collision-free, else stop-at-corner Ruckig.
        `speed`: a fraction of the velocity limits other than the planner's."""
        scale = self.speed if speed is None else speed
        traj = None
        if len(path) >= 2:
            try:
                cand = enforce_limits(time_optimal(path, self.limits, dt=self.dt, scale=scale,
                                                   densify_step=0.02 if straight else 0.05), self.limits)
                fine = cand.q[:0]
                # A spline through corners leaves the checked segments: re-check it. Straight tool motions are
                # dense (cartesian_step apart), so their spline stays within a fraction of a millimetre.
                if not straight and len(_corners(path)) > 2:
                    from m2s_ros.core.planning.rrt import densify

                    fine = densify(cand.q, self.settings.verify_resolution)
                if not check_limits(cand, self.limits) and not any(checker.in_collision(q) for q in fine):
                    traj = cand
            except Exception as e:  # noqa: BLE001 - toppra can fail on degenerate paths; the fallback covers it
                log.debug("toppra failed: %s", e)
        if traj is None:
            traj = enforce_limits(segments_rest_to_rest(path, self.limits, dt=self.dt, scale=scale), self.limits)
        bad = check_limits(traj, self.limits)
        if bad:
            raise _Fail("trajectory_limits", "; ".join(bad))
        return traj

    def _slow(self, traj: Trajectory, path: np.ndarray, checker, length: float) -> Trajectory:
        """`traj` retimed so that the tool's peak speed over its `length` m is about `insert_speed` (a time-optimal
        profile peaks at about 1.5 times its mean)."""
        need = 1.5 * length / self.insert_speed if self.insert_speed > 0 else 0.0
        if traj.duration >= need or traj.duration <= 0:
            return traj
        # durations scale as 1 / speed for a velocity-limited profile (accelerations scale with its square)
        return self._trajectory(path, checker, straight=True, speed=max(0.01, self.speed * traj.duration / need))

    def _free_path(self, arm: str, q0: np.ndarray, q1: np.ndarray, checker) -> tuple[np.ndarray, dict]:
        kin = self.kin[arm]
        res = plan_joint_path(lambda q: not checker.in_collision(q), q0, q1, kin.lower, kin.upper, self.settings)
        if not res.ok:
            raise _Fail(res.reason, res.message)
        return res.path, {"rrt_ms": 1e3 * res.stats.get("rrt_s", res.plan_time),
                          "rrt_cpu_ms": 1e3 * res.stats.get("rrt_cpu_s", res.plan_time), "plan_ms": 1e3 * res.plan_time,
                          "path_length": path_length(res.path), "checks": res.n_checks}

    def _free_motion(self, arm: str, q0: np.ndarray, q1: np.ndarray,
                     checker_for: Callable[[float], Any]) -> tuple[np.ndarray, dict, Trajectory]:
        """A free path and its trajectory, keeping `free_padding` from parts and the other arm where it can."""
        last: _Fail | None = None
        for pad in ([self.free_padding, 0.0] if self.free_padding > 0 else [0.0]):
            checker = checker_for(pad)
            try:
                path, st = self._free_path(arm, q0, q1, checker)
                traj = self._trajectory(path, checker)
                self._count(checker)
                st["padding"] = pad
                return path, st, traj
            except _Fail as f:
                self._count(checker)
                last = f
        raise last

    # -- public API ------------------------------------------------------------------------------------------------
    def plan_move(self, arm: str, scene: PlanningScene, q_start: Sequence[float], *, goal_joints: Sequence[float] | None = None,
                  goal_pose: np.ndarray | None = None) -> MotionResult:
        """Free move to joints or to a tool pose (T_world_tool), holding whatever the arm holds."""
        t0 = time.perf_counter()
        try:
            self._arm(arm)
            held = scene.holding.get(arm)
            grip = gripper_drive_for_width(held.width, self.limits) if held else None
            checker = self._checker(arm, scene, held=held, gripper=grip)
            q0 = np.asarray(q_start, float)
            if goal_joints is not None:
                q1 = np.asarray(goal_joints, float)
            elif goal_pose is not None:
                q1 = self._ik(arm, goal_pose, q0, checker)
            else:
                raise _Fail("invalid_request", "give goal_joints or goal_pose")
            path, st, traj = self._free_motion(
                arm, q0, q1, lambda pad: self._checker(arm, scene, held=held, gripper=grip, padding=pad))
            self._count(checker)
            st.update(total_ms=1e3 * (time.perf_counter() - t0), duration=traj.duration, bound=traj.bound)
            return MotionResult(True, trajectory=traj, path=path, stats=st)
        except _Fail as f:
            return MotionResult(False, f.reason, f.message, stats={"total_ms": 1e3 * (time.perf_counter() - t0)})

    def _arm(self, arm: str) -> None:
        if arm not in self.kin:
            raise _Fail("unknown_arm", f"unknown arm {arm!r} (have {sorted(self.kin)})")

    def rank_grasps(self, arm: str, part_id: str, scene: PlanningScene, q_start: np.ndarray,
                    toward: Sequence[np.ndarray] | None = None) -> list[tuple[float, Grasp, np.ndarray]]:
        """Feasible grasps (IK, collision-free at grasp and pre-grasp), best first: reachability and clearance.
        With `toward` (where the part goes next, T_world_mesh each), only grasps with which the arm reaches one of
        those places: a frame taken by its far bar could not be set down on the chair."""
        sp = scene.parts[part_id]
        group = [scene.parts[p] for p in scene.group(part_id)]
        pts = np.vstack([member.world_points() for member in group])
        pieces = [transform_points(member.T_world_mesh, v) for member in group if member.points is None
                  for v in member.body().vertex_sets()]
        cands = grasp_candidates(pts, self.grasp_settings, table_z=0.0, pieces=pieces or None)
        checker = self._checker(arm, scene)
        ranked = []
        for g in cands[: self.max_grasp_attempts]:
            if len(ranked) >= self.max_grasps:
                break
            try:
                q_pre = self._ik(arm, g.pre_grasp(self.grasp_settings.approach_distance), q_start, checker,
                                 n_seeds=min(self.ik_seeds, 4))
                q_g = self._ik(arm, g.T_world_tool, q_pre, checker, n_seeds=min(self.ik_seeds, 4))
            except _Fail:
                continue
            if toward is not None and not self._reaches(arm, g.T_tool_mesh(sp.T_world_mesh), toward, q_g):
                continue
            clearance = checker.min_distance(q_g, "body:") if hasattr(checker, "min_distance") else 0.05
            # Reachability: near the current configuration; clearance: far from everything but the target.
            score = g.prior - 0.1 * float(np.linalg.norm(q_pre - q_start)) + 2.0 * min(clearance, 0.05)
            ranked.append((score, g, q_pre))
        self._count(checker)
        ranked.sort(key=lambda r: -r[0])
        return ranked

    def _reaches(self, arm: str, T_tool_mesh: np.ndarray, places: Sequence[np.ndarray], q_ref: np.ndarray) -> bool:
        """The arm has an IK solution (joint limits only) holding the part at one of `places`."""
        for T in places:
            if self.kin[arm].ik(T @ invert(T_tool_mesh), q_ref, n_seeds=4, seed=0, accept=lambda q: True).q is not None:
                return True
        return False

    def plan_pick(self, arm: str, part_id: str, scene: PlanningScene, q_start: Sequence[float],
                  toward: Sequence[np.ndarray] | None = None) -> PickPlan:
        t0 = time.perf_counter()
        try:
            self._arm(arm)
            if part_id not in scene.parts:
                raise _Fail("unknown_part", f"no part {part_id!r} in the scene")
            q0 = np.asarray(q_start, float)
            ranked = self.rank_grasps(arm, part_id, scene, q0, toward)
            if not ranked:
                raise _Fail("no_grasp", f"no reachable, collision-free grasp of {part_id}")
            gs = self.grasp_settings
            last = _Fail("no_grasp", "no grasp could be planned")
            T_world_mesh = scene.parts[part_id].T_world_mesh
            for _, g, q_pre in ranked:
                try:
                    free = self._checker(arm, scene)
                    path, st, approach = self._free_motion(
                        arm, q0, q_pre, lambda pad: self._checker(arm, scene, padding=pad))
                    # Descent: the open fingers straddle the part; nothing may touch.
                    down = self._straight(arm, q_pre, g.pre_grasp(gs.approach_distance), g.T_world_tool, free)
                    grasp = self._trajectory(down, free, straight=True)
                    hold = Holding(part_id, g.T_tool_mesh(T_world_mesh), g.width)
                    closed = gripper_drive_for_width(g.width, self.limits)
                    # Lift: the part leaves the table and whatever it rests on or leans against, which it may touch.
                    under = {frozenset((part_id, TABLE_ID))} | {frozenset((part_id, p)) for p in
                                                                  self._touching(scene, part_id)}
                    lift_checker = self._checker(arm, scene, held=hold, gripper=closed, allowed=under)
                    up = self._straight(arm, down[-1], g.T_world_tool, g.lifted(gs.lift_distance), lift_checker)
                    lift = self._trajectory(up, lift_checker, straight=True)
                    for c in (free, lift_checker):
                        self._count(c)
                    st.update(total_ms=1e3 * (time.perf_counter() - t0), n_grasps=len(ranked),
                              duration=approach.duration + grasp.duration + lift.duration,
                              bound=approach.bound + grasp.bound + lift.bound)
                    return PickPlan(True, approach=approach, grasp=grasp, lift=lift, grasp_pose=g.T_world_tool,
                                    T_tool_mesh=hold.T_tool_mesh, width=g.width, gripper_closed=closed, kind=g.kind,
                                    stats=st)
                except _Fail as f:
                    last = f
            raise last
        except _Fail as f:
            return PickPlan(False, f.reason, f.message, stats={"total_ms": 1e3 * (time.perf_counter() - t0)})

    def plan_place(self, arm: str, held: Holding, T_world_mesh_target: np.ndarray, scene: PlanningScene,
                   q_start: Sequence[float], *, mating: Sequence[str] = (),
                   insertion_dir: Sequence[float] | None = None, backoff: float | None = None) -> PlacePlan:
        """Carry the held part to its target: pre-place, straight insertion (contact with `mating` parts allowed),
        release, retreat. `backoff` (m): the part is in contact with its mate now (a try of the insertion search):
        the carry is one straight tool move to `backoff` before the target, contact allowed, not a free motion.
        `insertion_dir` None: straight down, else sideways towards the mating parts (a box's lower slat goes onto the
        end panels' edges from outside: from above it would pass through their upper edges)."""
        if insertion_dir is not None:
            return self._place_clear(arm, held, T_world_mesh_target, scene, q_start, mating, insertion_dir, backoff)
        first = self._place_clear(arm, held, T_world_mesh_target, scene, q_start, mating, (0.0, 0.0, -1.0), backoff)
        side = self._towards_mates(held, T_world_mesh_target, scene, mating)
        if first.ok or side is None or first.reason not in ("goal_in_collision", "no_ik", "straight_path_in_collision",
                                                            "no_straight_path"):
            return first
        again = self._place_clear(arm, held, T_world_mesh_target, scene, q_start, mating, side, backoff)
        if again.ok:
            again.stats["insertion_dir"] = [round(float(v), 4) for v in side]
        return again if again.ok else first

    def _place_clear(self, arm: str, held: Holding, T_world_mesh_target: np.ndarray, scene: PlanningScene,
                     q_start: Sequence[float], mating: Sequence[str], insertion_dir: Sequence[float],
                     backoff: float | None) -> PlacePlan:
        """`_place_along`, with the pre-place pose far enough back that the part is clear of its mates there: a
        box's upper slat 8 cm above its target still overlaps the end panels' edges (1 mm apart by design), and the
        free carry into that pose pressed on them (300 N) when the grasp or the scene was 1-3 mm off. Falls back to
        `preplace_distance` when the farther pose cannot be planned."""
        away, clear = None, 0.0
        if backoff is None:
            clear = self._clear_of_mates(held, T_world_mesh_target, scene, mating, insertion_dir)
            away = self._towards_mates(held, T_world_mesh_target, scene, mating) if clear > 0 else None
            if away is not None and self.beside_bias > 0:
                # a part that goes in beside its mates, 1 mm from them by design, is aimed a little wide of them: a
                # box slat 1 mm inward landed on both end panels' edges (7 of 10 layouts); the world's capture range
                # takes it in from there
                T_world_mesh_target = T_world_mesh_target.copy()
                T_world_mesh_target[:3, 3] -= self.beside_bias * away
        plan = None
        if backoff is None and clear > self.preplace:
            plan = self._place_along(arm, held, T_world_mesh_target, scene, q_start, mating, insertion_dir,
                                     None, pre=clear)
            if plan.ok:
                plan.stats["preplace"] = round(clear, 4)
        if plan is None or not plan.ok:
            plan = self._place_along(arm, held, T_world_mesh_target, scene, q_start, mating, insertion_dir, backoff)
        if plan.ok and away is not None and self.beside_bias > 0:
            plan.stats["beside_bias"] = self.beside_bias
        return plan

    def _clear_of_mates(self, held: Holding, T_world_mesh_target: np.ndarray, scene: PlanningScene,
                        mating: Sequence[str], insertion_dir: Sequence[float]) -> float:
        """How far back along the insertion axis (m) the part at its target must be to clear every mating part it
        goes in beside: their footprints across that axis (bounding boxes) are apart but within CLEAR_MARGIN. A mate
        whose footprint the part's overlaps is one it lands on or goes into (a leg on a seat, a slat into the end
        panels' edges, which goes in sideways): it sets no distance. 0: no mate is beside it."""
        mates = _mates(scene, mating)
        if not mates or held.part not in scene.parts:
            return 0.0
        up = -np.asarray(insertion_dir, float) / np.linalg.norm(insertion_dir)
        e1 = np.cross(up, (1.0, 0.0, 0.0) if abs(up[0]) < 0.9 else (0.0, 1.0, 0.0))
        e1 /= np.linalg.norm(e1)
        B = np.c_[e1, np.cross(up, e1)]
        P = transform_points(T_world_mesh_target, self._group_body(scene, held.part).all_points())
        p_lo, p_hi = (P @ B).min(axis=0), (P @ B).max(axis=0)
        need = 0.0
        for g in mates:
            Q = scene.parts[g].world_points()
            q_lo, q_hi = (Q @ B).min(axis=0), (Q @ B).max(axis=0)
            near = np.all(q_hi >= p_lo - CLEAR_MARGIN) and np.all(q_lo <= p_hi + CLEAR_MARGIN)
            overlap = np.all(q_hi > p_lo) and np.all(q_lo < p_hi)
            if near and not overlap:
                need = max(need, float((Q @ up).max() - (P @ up).min()))
        return need + CLEAR_MARGIN if need > 0 else 0.0

    def _towards_mates(self, held: Holding, T_world_mesh_target: np.ndarray, scene: PlanningScene,
                       mating: Sequence[str]) -> np.ndarray | None:
        """Horizontal unit direction from the held part at its target to the centre of its mating parts (and what
        is fastened to them), or None when they are (nearly) straight below it."""
        mates = _mates(scene, mating)
        if not mates or held.part not in scene.parts:
            return None
        c_mates = np.vstack([scene.parts[g].world_points() for g in mates]).mean(axis=0)
        c_part = transform_points(T_world_mesh_target, self._group_body(scene, held.part).all_points()).mean(axis=0)
        d = c_mates - c_part
        d[2] = 0.0
        n = float(np.linalg.norm(d))
        return d / n if n > 0.01 else None

    def _place_along(self, arm: str, held: Holding, T_world_mesh_target: np.ndarray, scene: PlanningScene,
                     q_start: Sequence[float], mating: Sequence[str], insertion_dir: Sequence[float],
                     backoff: float | None, pre: float | None = None) -> PlacePlan:
        t0 = time.perf_counter()
        try:
            self._arm(arm)
            q0 = np.asarray(q_start, float)
            d = np.asarray(insertion_dir, float)
            d = d / np.linalg.norm(d)
            pre = float(backoff) if backoff is not None else (self.preplace if pre is None else float(pre))
            T_tool_target = T_world_mesh_target @ invert(held.T_tool_mesh)
            T_pre = T_tool_target.copy()
            T_pre[:3, 3] -= pre * d
            closed = gripper_drive_for_width(held.width, self.limits)
            scene_c = PlanningScene(scene.parts, scene.arm_states, scene.arm_motions, {**scene.holding, arm: held})
            carry_checker = self._checker(arm, scene_c, held=held, gripper=closed)
            # Insertion: the held part (and what is fastened to it) may touch its mating parts, and every part
            # fastened to them (a slat laid across a box's end panels mates with the subassembly), and the table
            # when it comes to rest on it.
            mates = _mates(scene_c, mating)
            allowed = {frozenset((h, g)) for h in (held.part, *scene_c.group(held.part)) for g in mates if h != g}
            body = self._group_body(scene_c, held.part)
            target_pts = transform_points(T_world_mesh_target, body.all_points())
            if target_pts[:, 2].min() < 0.005:
                allowed.add(frozenset((held.part, TABLE_ID)))
            ins_checker = self._checker(arm, scene_c, held=held, gripper=closed, allowed=allowed)
            if backoff is None:
                q_pre = self._ik(arm, T_pre, q0, carry_checker)
                path, st, carry = self._free_motion(
                    arm, q0, q_pre, lambda pad: self._checker(arm, scene_c, held=held, gripper=closed, padding=pad))
            else:  # out of contact and across in one straight line: a few mm, where a free motion cannot start
                out = self._straight(arm, q0, self.kin[arm].fk(q0), T_pre, ins_checker)
                q_pre, st = out[-1], {"carry": "straight"}
                carry = self._trajectory(out, ins_checker, straight=True)
            ins = self._straight(arm, q_pre, T_pre, T_tool_target, ins_checker)
            insert = self._slow(self._trajectory(ins, ins_checker, straight=True), ins, ins_checker, pre)
            # Released: the part stays at its target; the open gripper backs out along the insertion direction.
            parts_after = dict(scene.parts)
            if held.part in parts_after:
                sp = parts_after[held.part]
                parts_after[held.part] = ScenePart(sp.id, T_world_mesh_target, sp.meshes, sp.points, sp.fastened_to)
            holding_after = {a: h for a, h in scene.holding.items() if a != arm}
            scene_r = PlanningScene(parts_after, scene.arm_states, scene.arm_motions, holding_after)
            ret_checker = self._checker(arm, scene_r, allowed={frozenset(("gripper", p)) for p in scene_r.group(held.part)})
            T_ret = T_tool_target.copy()
            T_ret[:3, 3] -= self.grasp_settings.approach_distance * T_tool_target[:3, 2]
            ret = self._straight(arm, ins[-1], T_tool_target, T_ret, ret_checker)
            retreat = self._trajectory(ret, ret_checker, straight=True)
            for c in (carry_checker, ins_checker, ret_checker):
                self._count(c)
            st.update(total_ms=1e3 * (time.perf_counter() - t0), duration=carry.duration + insert.duration + retreat.duration,
                      bound=carry.bound + insert.bound + retreat.bound)
            return PlacePlan(True, carry=carry, insert=insert, retreat=retreat, stats=st)
        except _Fail as f:
            return PlacePlan(False, f.reason, f.message, stats={"total_ms": 1e3 * (time.perf_counter() - t0)})
