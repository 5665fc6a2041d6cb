"""Time parameterisation: TOPP-RA along a whole path, Ruckig state to state, limits checked before anything returns.

- `time_optimal(path)`: a C2 spline through the (densified) waypoints, time-optimally parameterised by toppra under
  the xArm6 velocity and acceleration limits. The spline hugs the straight segments the planner checked (dense
  waypoints); callers re-check the sampled trajectory for collisions and fall back to `segments_rest_to_rest`.
- `segments_rest_to_rest(path)`: Ruckig, one jerk-limited, phase-synchronised (straight in joint space) motion per
  segment, stopping at each corner; exact on the checked segments. Ruckig's PyPI edition has no intermediate
  waypoints (they need its cloud service), hence one call per segment.
- `check_limits(traj)`: positions, velocities, accelerations (and jerk where asked) within limits at every sample,
  and the samples consistent with each other; returns the violations (empty = OK).
- Every trajectory carries `bound`: the time-optimal duration under velocity + acceleration limits for its path
  (toppra on the same spline, or the bang-bang time of each stop-at-corner segment), so duration / bound says what
  jerk limits and safety scaling cost.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from m2s_ros.core.cell_config import POSITION_LIMIT_TOL, Limits

log = logging.getLogger(__name__)
_toppra_quiet = False


@dataclass
class Trajectory:
    """Sampled joint trajectory: t (N,), q/qd/qdd (N, 6)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    bound: float  # time-optimal duration (vel + acc limits) along the same path
    method: str = "toppra"
    info: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def to_json(self, joint_names: Sequence[str]) -> dict:
        """msg_schemas/joint_trajectory.json."""
        return {
            "schema": "joint_trajectory",
            "joint_names": list(joint_names),
            "points": [
                {"positions": [float(v) for v in q], "velocities": [float(v) for v in qd],
                 "accelerations": [float(v) for v in qdd], "time_from_start": float(t)}
                for t, q, qd, qdd in zip(self.t, self.q, self.qd, self.qdd)
            ],
        }

    @staticmethod
    def concatenate(parts: Sequence["Trajectory"]) -> "Trajectory":
        """Trajectories one after the other (each starts where the last ended, at rest)."""
        parts = [p for p in parts if p is not None and len(p.t)]
        ts, qs, qds, qdds, off = [], [], [], [], 0.0
        for k, p in enumerate(parts):
            sl = slice(1 if k else 0, None)
            ts.append(p.t[sl] + off)
            qs.append(p.q[sl])
            qds.append(p.qd[sl])
            qdds.append(p.qdd[sl])
            off += p.duration
        return Trajectory(np.concatenate(ts), np.vstack(qs), np.vstack(qds), np.vstack(qdds),
                          sum(p.bound for p in parts), "+".join(sorted({p.method for p in parts})))

    @staticmethod
    def stationary(q: np.ndarray) -> "Trajectory":
        z = np.zeros((1, len(q)))
        return Trajectory(np.zeros(1), np.asarray(q, float)[None], z, z.copy(), 0.0, "hold")


def _toppra():
    global _toppra_quiet
    import toppra as ta

    if not _toppra_quiet:
        ta.setup_logging("WARNING")
        logging.getLogger("toppra").setLevel(logging.WARNING)
        _toppra_quiet = True
    return ta


def rest_to_rest_time(dist: float, vmax: float, amax: float) -> float:
    """Minimum time for a 1-D rest-to-rest move under velocity and acceleration limits (bang-bang / trapezoid)."""
    d = abs(dist)
    if d < 1e-12:
        return 0.0
    if d <= vmax * vmax / amax:
        return 2.0 * np.sqrt(d / amax)
    return d / vmax + vmax / amax


def segment_bound(a: np.ndarray, b: np.ndarray, limits: Limits) -> float:
    """Time-optimal rest-to-rest time along the straight segment a -> b (the slowest joint binds)."""
    return max(rest_to_rest_time(d, v, acc) for d, v, acc in zip(b - a, limits.velocity, limits.acceleration))


def _dedupe(path: np.ndarray) -> np.ndarray:
    keep = [0] + [k for k in range(1, len(path)) if np.linalg.norm(path[k] - path[k - 1]) > 1e-9]
    return path[keep]


def time_optimal(path: np.ndarray, limits: Limits, *, dt: float = 0.02, densify_step: float = 0.05,
                 scale: float = 1.0, gridpoints: int | None = None) -> Trajectory:
    """TOPP-RA on a cubic spline through the waypoints (densified to `densify_step` rad), sampled every `dt`.

    `scale` (0, 1] scales the velocity and acceleration limits (a speed factor).
    """
    from m2s_ros.core.planning.rrt import densify

    ta = _toppra()
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    path = _dedupe(np.asarray(path, float))
    if len(path) < 2:
        return Trajectory.stationary(path[0])
    wp = densify(path, densify_step) if densify_step else path
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))]
    spline = ta.SplineInterpolator(s, wp, bc_type="clamped")
    v = np.asarray(limits.velocity, float) * scale
    a = np.asarray(limits.acceleration, float) * scale * scale
    cons = [constraint.JointVelocityConstraint(np.c_[-v, v]), constraint.JointAccelerationConstraint(np.c_[-a, a])]
    n_grid = gridpoints or int(np.clip(20 * len(wp), 100, 1500))
    inst = algo.TOPPRA(cons, spline, gridpoints=np.linspace(0, s[-1], n_grid), parametrizer="ParametrizeConstAccel")
    jt = inst.compute_trajectory(0.0, 0.0)
    if jt is None:
        raise RuntimeError("toppra found no feasible parameterisation")
    T = float(jt.duration)
    n = max(2, int(np.ceil(T / dt)) + 1)
    t = np.linspace(0.0, T, n)
    q, qd, qdd = jt(t), jt(t, 1), jt(t, 2)
    q[0], q[-1] = path[0], path[-1]
    qd[0] = qd[-1] = 0.0
    # toppra's limits hold at its grid points; between them the spline may exceed them by a hair: slow down.
    traj = enforce_limits(Trajectory(t, q, qd, qdd, bound=T, method="toppra", info={"spline_waypoints": len(wp)}),
                          _scaled(limits, scale))
    _require_limits(traj, limits)
    return traj


def _scaled(limits: Limits, scale: float) -> Limits:
    if scale == 1.0:
        return limits
    return Limits(limits.lower, limits.upper, np.asarray(limits.velocity) * scale,
                  np.asarray(limits.acceleration) * scale * scale, np.asarray(limits.jerk) * scale ** 3,
                  limits.gripper_open, limits.gripper_closed)


def _require_limits(traj: "Trajectory", limits: Limits) -> None:
    bad = check_limits(traj, limits)
    if bad:
        raise TrajectoryLimitError("; ".join(bad))


class TrajectoryLimitError(RuntimeError):
    """A trajectory that would leave the joint limits (never returned)."""


def ruckig_segment(a: np.ndarray, b: np.ndarray, limits: Limits, *, dt: float = 0.02, scale: float = 1.0) -> Trajectory:
    """Jerk-limited rest-to-rest motion a -> b (Ruckig, phase synchronisation: a straight line in joint space)."""
    from ruckig import InputParameter, Result, Ruckig, Synchronization
    from ruckig import Trajectory as RTrajectory

    dof = len(a)
    otg = Ruckig(dof)
    inp = InputParameter(dof)
    inp.current_position = [float(x) for x in a]
    inp.target_position = [float(x) for x in b]
    inp.max_velocity = [float(x) * scale for x in limits.velocity]
    inp.max_acceleration = [float(x) * scale * scale for x in limits.acceleration]
    inp.max_jerk = [float(x) * scale ** 3 for x in limits.jerk]
    inp.synchronization = Synchronization.Phase
    rt = RTrajectory(dof)
    res = otg.calculate(inp, rt)
    if res not in (Result.Working, Result.Finished):
        raise RuntimeError(f"ruckig failed: {res}")
    T = float(rt.duration)
    n = max(2, int(np.ceil(T / dt)) + 1)
    t = np.linspace(0.0, T, n)
    q, qd, qdd = (np.array(x) for x in zip(*[rt.at_time(float(tt)) for tt in t]))
    q[0], q[-1] = a, b
    traj = Trajectory(t, q, qd, qdd, bound=segment_bound(np.asarray(a), np.asarray(b), limits), method="ruckig")
    _require_limits(traj, limits)
    return traj


def segments_rest_to_rest(path: np.ndarray, limits: Limits, *, dt: float = 0.02, scale: float = 1.0) -> Trajectory:
    """Ruckig per segment, stopping at each waypoint: the trajectory stays exactly on the checked segments."""
    path = _dedupe(np.asarray(path, float))
    if len(path) < 2:
        return Trajectory.stationary(path[0])
    return Trajectory.concatenate([ruckig_segment(a, b, limits, dt=dt, scale=scale) for a, b in zip(path[:-1], path[1:])])


def check_limits(traj: Trajectory, limits: Limits, *, tol: float = 1e-3, check_jerk: bool = False) -> list[str]:
    """Violations of the joint limits at the samples (empty list = within limits)."""
    bad = []
    lo, hi = np.asarray(limits.lower), np.asarray(limits.upper)
    if not (np.all(np.isfinite(traj.q)) and np.all(np.isfinite(traj.qd)) and np.all(np.isfinite(traj.qdd))):
        return ["non-finite values"]
    if np.any(np.diff(traj.t) <= 0):
        bad.append("time_from_start not increasing")
    if np.any(traj.q < lo - POSITION_LIMIT_TOL) or np.any(traj.q > hi + POSITION_LIMIT_TOL):
        bad.append("position outside limits")
    vr = np.max(np.abs(traj.qd) / np.asarray(limits.velocity)) if len(traj.t) else 0.0
    ar = np.max(np.abs(traj.qdd) / np.asarray(limits.acceleration)) if len(traj.t) else 0.0
    if vr > 1 + tol:
        bad.append(f"velocity {vr:.3f} x limit")
    if ar > 1 + tol:
        bad.append(f"acceleration {ar:.3f} x limit")
    if len(traj.t) > 2:
        # The samples must agree with each other: finite-difference velocity against the reported one.
        dtv = np.diff(traj.t)[:, None]
        fd = np.diff(traj.q, axis=0) / dtv
        mid = 0.5 * (traj.qd[1:] + traj.qd[:-1])
        if np.max(np.abs(fd - mid)) > 0.05 * np.max(limits.velocity):
            bad.append("velocities inconsistent with positions")
        if check_jerk:
            jr = np.max(np.abs(np.diff(traj.qdd, axis=0) / dtv) / np.asarray(limits.jerk))
            if jr > 1 + 0.05:
                bad.append(f"jerk {jr:.3f} x limit")
    return bad


def enforce_limits(traj: Trajectory, limits: Limits, *, tol: float = 1e-3, max_rounds: int = 4) -> Trajectory:
    """Uniformly slow a trajectory down until its sampled velocities and accelerations are within limits."""
    for _ in range(max_rounds):
        vr = float(np.max(np.abs(traj.qd) / np.asarray(limits.velocity)))
        ar = float(np.max(np.abs(traj.qdd) / np.asarray(limits.acceleration)))
        if vr <= 1 + tol / 4 and ar <= 1 + tol / 4:
            return traj
        k = max(vr, np.sqrt(ar), 1.0) * (1.0 + 1e-4)  # land strictly inside
        traj = Trajectory(traj.t * k, traj.q, traj.qd / k, traj.qdd / (k * k), traj.bound, traj.method,
                          {**traj.info, "time_scaled": float(k) * traj.info.get("time_scaled", 1.0)})
    return traj
