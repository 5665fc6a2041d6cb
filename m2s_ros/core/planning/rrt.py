"""Sampling-based planning with OMPL: RRT-Connect in joint space, and the object-centric SE(3) mode.

Both return a `PathResult`: a path, or a failure reason a caller can act on (`start_in_collision`,
`goal_in_collision`, `timeout`, `invalid_request`), never an exception for an unsolvable query.

OMPL's validity resolution is a fraction of the space's extent; the config gives it in radians (joint space) or
metres (SE(3)) and it is converted here. Every returned path is re-checked at `verify_resolution` (finer than the
planner's) so that thin obstacles cannot hide between the planner's samples.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

log = logging.getLogger(__name__)

_ompl_quiet = False
_ompl_seeded = False


def _ompl():
    """Import OMPL lazily (it is heavy) and silence its per-solve info lines."""
    global _ompl_quiet
    from ompl import base as ob, geometric as og, util as ou

    if not _ompl_quiet:
        ou.setLogLevel(ou.LOG_WARN)
        _ompl_quiet = True
    return ob, og, ou


def seed_ompl(seed: int) -> None:
    """Seed OMPL's global RNG; only the first call in a process counts (OMPL refuses once sampling started)."""
    global _ompl_seeded
    if _ompl_seeded:
        return
    _, _, ou = _ompl()
    ou.RNG.setSeed(int(seed) + 1)  # OMPL rejects seed 0
    _ompl_seeded = True


@dataclass
class PlannerSettings:
    range: float = 0.6  # rad, RRT-Connect step
    resolution: float = 0.01  # rad between validity checks along an edge
    verify_resolution: float = 0.004  # rad, final re-check of the returned path
    time_limit: float = 1.0  # s
    simplify: bool = True
    simplify_time: float = 0.02  # s

    @staticmethod
    def from_params(p: dict) -> "PlannerSettings":
        d = PlannerSettings()
        return PlannerSettings(
            range=float(p.get("range", d.range)), resolution=float(p.get("resolution", d.resolution)),
            verify_resolution=float(p.get("verify_resolution", d.verify_resolution)),
            time_limit=float(p.get("time_limit", d.time_limit)), simplify=bool(p.get("simplify", d.simplify)),
            simplify_time=float(p.get("simplify_time", d.simplify_time)),
        )


@dataclass
class PathResult:
    path: np.ndarray | None  # (K, D) waypoints, start first
    reason: str = ""  # "" on success
    message: str = ""
    plan_time: float = 0.0  # s, RRT-Connect solve + simplification
    n_checks: int = 0
    stats: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.path is not None


def densify(path: np.ndarray, step: float) -> np.ndarray:
    """Waypoints with at most `step` (max-norm) between neighbours, same corners."""
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / step)))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.asarray(out)


def segment_valid(is_valid: Callable[[np.ndarray], bool], a: np.ndarray, b: np.ndarray, step: float) -> bool:
    """Straight segment a -> b checked every `step` (max-norm), endpoints included, coarse-to-fine order."""
    n = max(1, int(np.ceil(np.max(np.abs(b - a)) / step)))
    # Bisection order finds a collision in the middle of a long edge early.
    order, seen, stack = [], set(), [(0, n)]
    while stack:
        lo, hi = stack.pop(0)
        mid = (lo + hi) // 2
        if mid not in seen and lo < mid < hi:
            seen.add(mid)
            order.append(mid)
            stack += [(lo, mid), (mid, hi)]
    for k in [0, n] + order:
        if not is_valid(a + (b - a) * (k / n)):
            return False
    return True


def shortcut(is_valid: Callable[[np.ndarray], bool], path: np.ndarray, step: float) -> np.ndarray:
    """Greedy shortcutting: from each kept waypoint, jump to the farthest one reachable in a straight line."""
    out, i = [path[0]], 0
    while i < len(path) - 1:
        for j in range(len(path) - 1, i, -1):
            if j == i + 1 or segment_valid(is_valid, path[i], path[j], step):
                out.append(path[j])
                i = j
                break
    return np.asarray(out)


def path_valid(is_valid: Callable[[np.ndarray], bool], path: np.ndarray, step: float) -> bool:
    return all(segment_valid(is_valid, a, b, step) for a, b in zip(path[:-1], path[1:]))


def plan_joint_path(
    is_valid: Callable[[np.ndarray], bool],
    q_start: Sequence[float],
    q_goal: Sequence[float],
    lower: Sequence[float],
    upper: Sequence[float],
    settings: PlannerSettings = PlannerSettings(),
) -> PathResult:
    """RRT-Connect from q_start to q_goal within [lower, upper]; `is_valid(q)` is the collision check."""
    ob, og, _ = _ompl()
    qs, qg = np.asarray(q_start, float), np.asarray(q_goal, float)
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    dim = len(qs)
    if qs.shape != qg.shape or qs.shape != lo.shape:
        return PathResult(None, "invalid_request", "start, goal and limits differ in size")
    if np.any(qs < lo - 1e-6) or np.any(qs > hi + 1e-6):
        return PathResult(None, "start_out_of_limits", f"start {np.round(qs, 3).tolist()} outside the joint limits")
    if np.any(qg < lo - 1e-6) or np.any(qg > hi + 1e-6):
        return PathResult(None, "goal_out_of_limits", f"goal {np.round(qg, 3).tolist()} outside the joint limits")
    qs, qg = np.clip(qs, lo, hi), np.clip(qg, lo, hi)
    counter = [0]

    def check(q: np.ndarray) -> bool:
        counter[0] += 1
        return is_valid(q)

    if not check(qs):
        return PathResult(None, "start_in_collision", "the start configuration is in collision", n_checks=counter[0])
    if not check(qg):
        return PathResult(None, "goal_in_collision", "the goal configuration is in collision", n_checks=counter[0])

    space = ob.RealVectorStateSpace(dim)
    bounds = ob.RealVectorBounds(dim)
    for i in range(dim):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    buf = np.empty(dim)

    def validity(state) -> bool:
        for i in range(dim):
            buf[i] = state[i]
        return check(buf)

    ss.setStateValidityChecker(validity)
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(min(1.0, settings.resolution / space.getMaximumExtent()))
    planner = og.RRTConnect(si)
    planner.setRange(float(settings.range))
    ss.setPlanner(planner)
    start, goal = space.allocState(), space.allocState()
    for i in range(dim):
        start[i], goal[i] = float(qs[i]), float(qg[i])
    ss.setStartAndGoalStates(start, goal)
    t0, c0 = time.perf_counter(), time.process_time()
    status = ss.solve(float(settings.time_limit))
    t_solve = time.perf_counter() - t0
    cpu_solve = time.process_time() - c0  # CPU time: what the solve costs on an idle core
    n_solve = counter[0]
    if not ss.haveExactSolutionPath():
        return PathResult(None, "timeout", f"RRT-Connect found no path in {settings.time_limit:.2f} s ({status})",
                          plan_time=t_solve, n_checks=counter[0], stats={"rrt_s": t_solve})
    raw = _states(ss.getSolutionPath(), dim)
    raw[0], raw[-1] = qs, qg
    path = raw
    if settings.simplify and len(raw) > 2:
        # Greedy shortcut first (few checks: most cell queries straighten to one or two segments), then OMPL's
        # simplifier for what is left.
        path = shortcut(check, raw, settings.resolution)
        if len(path) > 2 and settings.simplify_time > 0:
            sol = og.PathGeometric(si)
            for q in path:
                st = space.allocState()
                for i in range(dim):
                    st[i] = float(q[i])
                sol.append(st)
            og.PathSimplifier(si).simplify(sol, float(settings.simplify_time))
            path = _states(sol, dim)
    t_total = time.perf_counter() - t0
    path[0], path[-1] = qs, qg
    # Re-check at the fine resolution; if the simplified path fails, fall back to the raw one.
    if not path_valid(check, path, settings.verify_resolution):
        if path_valid(check, raw, settings.verify_resolution):
            path = raw
        else:
            return PathResult(None, "verify_failed", "the planned path failed the fine collision re-check",
                              plan_time=t_total, n_checks=counter[0])
    return PathResult(path, "", "", plan_time=t_total, n_checks=counter[0],
                      stats={"rrt_s": t_solve, "rrt_cpu_s": cpu_solve, "rrt_checks": n_solve, "waypoints_raw": len(raw), "waypoints": len(path)})


def _states(p, dim: int) -> np.ndarray:
    return np.array([[p.getState(k)[i] for i in range(dim)] for k in range(p.getStateCount())])


def path_length(path: np.ndarray) -> float:
    """Sum of joint-space (Euclidean) segment lengths."""
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) if path is not None and len(path) > 1 else 0.0


# -- object-centric SE(3) mode ---------------------------------------------------------------------------------------
def plan_object_path(
    body,
    start_pose: np.ndarray,
    goal_pose: np.ndarray,
    obstacles: Sequence,
    *,
    bounds: tuple[Sequence[float], Sequence[float]] = ((-0.7, -0.5, 0.0), (0.7, 0.5, 0.8)),
    allowed: set[str] = frozenset(),
    contact_tolerance: float = 0.001,
    resolution: float = 0.005,
    time_limit: float = 2.0,
    range_: float = 0.1,
    simplify: bool = True,
    _tries: int = 3,
) -> PathResult:
    """The part alone moves from start_pose to goal_pose (T_world_mesh) in SE(3) without hitting `obstacles`.

    `body` and `obstacles` are `collision.Body` objects (meshes or point clouds). Obstacles whose id is in `allowed`
    (the part's mating parts at an insertion) are ignored; others may touch within `contact_tolerance` (metres of
    penetration). The path is a list of 4x4 poses, shape (K, 4, 4). `resolution` is metres of translation.
    """
    import coal
    from scipy.spatial.transform import Rotation

    ob, og, _ = _ompl()
    # Plan the pose of the part's own centre, so that rotations turn the part about itself (a mesh frame may lie far
    # from the geometry: it is the assembled item's frame); convert back to T_world_mesh at the end.
    pts = body.all_points()
    T_mesh_c = np.eye(4)
    T_mesh_c[:3, 3] = (pts.min(axis=0) + pts.max(axis=0)) / 2
    T_c_mesh = np.linalg.inv(T_mesh_c)
    start_pose, goal_pose = np.asarray(start_pose, float), np.asarray(goal_pose, float)
    start_c, goal_c = start_pose @ T_mesh_c, goal_pose @ T_mesh_c
    geoms = [g for g in body.coal_geometries()]
    obs = []
    for o in obstacles:
        if o.id in allowed:
            continue
        for g in o.coal_geometries():
            obs.append((g, coal.Transform3s(o.T_world_body[:3, :3], o.T_world_body[:3, 3])))
    req = coal.CollisionRequest()
    req.security_margin = -float(contact_tolerance)
    counter = [0]

    def pose_valid(T_c: np.ndarray) -> bool:
        """Validity of the part with its centre at T_c."""
        counter[0] += 1
        T = T_c @ T_c_mesh
        tf = coal.Transform3s(T[:3, :3], T[:3, 3])
        for g in geoms:
            for og_, otf in obs:
                res = coal.CollisionResult()
                if coal.collide(g, tf, og_, otf, req, res):
                    return False
        return True

    if not pose_valid(start_c):
        return PathResult(None, "start_in_collision", "the part collides at its start pose", n_checks=counter[0])
    if not pose_valid(goal_c):
        return PathResult(None, "goal_in_collision", "the part collides at its target pose", n_checks=counter[0])
    space = ob.SE3StateSpace()
    b = ob.RealVectorBounds(3)
    lo, hi = np.minimum(bounds[0], np.minimum(start_c[:3, 3], goal_c[:3, 3])), \
        np.maximum(bounds[1], np.maximum(start_c[:3, 3], goal_c[:3, 3]))
    for i in range(3):
        b.setLow(i, float(lo[i]))
        b.setHigh(i, float(hi[i]))
    space.setBounds(b)
    ss = og.SimpleSetup(space)

    def to_T(s) -> np.ndarray:
        r = s.rotation()
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
        T[:3, 3] = [s.getX(), s.getY(), s.getZ()]
        return T

    def set_T(s, T: np.ndarray) -> None:
        s.setXYZ(*[float(v) for v in T[:3, 3]])
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        r = s.rotation()
        r.x, r.y, r.z, r.w = (float(v) for v in q)

    ss.setStateValidityChecker(lambda s: pose_valid(to_T(s)))
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(min(1.0, resolution / space.getMaximumExtent()))
    planner = og.RRTConnect(si)
    planner.setRange(float(range_))
    ss.setPlanner(planner)
    s0, s1 = space.allocState(), space.allocState()
    set_T(s0, start_c)
    set_T(s1, goal_c)
    ss.setStartAndGoalStates(s0, s1)
    t0 = time.perf_counter()
    ss.solve(float(time_limit))
    if not ss.haveExactSolutionPath():
        return PathResult(None, "timeout", f"no SE(3) path in {time_limit:.2f} s", plan_time=time.perf_counter() - t0,
                          n_checks=counter[0])
    if simplify:
        ss.simplifySolution(0.05)
    sol = ss.getSolutionPath()
    sol.interpolate(max(2, int(np.ceil(sol.length() / resolution))))
    centres = [to_T(sol.getState(k)) for k in range(sol.getStateCount())]
    # The planner checked its edges every `resolution`; the returned states (and the midpoints between them) must
    # all be valid too, else plan again at half the resolution.
    mids = []
    for k in range(sol.getStateCount() - 1):
        m = space.allocState()
        space.interpolate(sol.getState(k), sol.getState(k + 1), 0.5, m)
        mids.append(to_T(m))
    if not all(pose_valid(T) for T in centres[1:-1] + mids):
        if _tries <= 1:
            return PathResult(None, "verify_failed", "the SE(3) path failed its fine re-check",
                              plan_time=time.perf_counter() - t0, n_checks=counter[0])
        return plan_object_path(body, start_pose, goal_pose, obstacles, bounds=bounds, allowed=allowed,
                                contact_tolerance=contact_tolerance, resolution=resolution / 2, time_limit=time_limit,
                                range_=range_, simplify=simplify, _tries=_tries - 1)
    poses = np.array([T @ T_c_mesh for T in centres])
    poses[0], poses[-1] = start_pose, goal_pose
    return PathResult(poses, "", "", plan_time=time.perf_counter() - t0, n_checks=counter[0])
