"""Validation of a joint trajectory before anything moves, and sampling of the reference it describes.

A trajectory that breaks any rule is refused as a whole with the reason (`TrajectoryRejected.code` / `.reason`):
joint names, finite numbers, position / velocity / acceleration limits of the xArm6 (from the cell config),
continuity with the arm's present state, strictly increasing times.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from m2s_ros.core.cell_config import POSITION_LIMIT_TOL, Limits

# Relative slack on velocity/acceleration limits: time parameterisers land exactly on the limit.
LIMIT_SLACK = 1e-3


class TrajectoryRejected(ValueError):
    """The trajectory is refused; `code` is machine-readable, `reason` says which point and joint."""

    def __init__(self, code: str, reason: str):
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason


@dataclass(frozen=True)
class Trajectory:
    """Points in the arm's joint order. velocities/accelerations are None when the message had none."""

    joint_names: list[str]
    times: np.ndarray  # (N,)
    positions: np.ndarray  # (N, 6)
    velocities: np.ndarray | None = None
    accelerations: np.ndarray | None = None

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    @property
    def goal(self) -> np.ndarray:
        return self.positions[-1]

    def to_json(self) -> dict[str, Any]:
        pts = []
        for i, t in enumerate(self.times):
            pt: dict[str, Any] = {"positions": self.positions[i].tolist(), "time_from_start": float(t)}
            if self.velocities is not None:
                pt["velocities"] = self.velocities[i].tolist()
            if self.accelerations is not None:
                pt["accelerations"] = self.accelerations[i].tolist()
            pts.append(pt)
        return {"schema": "joint_trajectory", "joint_names": list(self.joint_names), "points": pts}


def cosine_move(joint_names: Sequence[str], q0: np.ndarray, q1: np.ndarray, duration: float = 1.0, n: int = 11
                ) -> Trajectory:
    """A rest-to-rest move q0 -> q1 on a half-cosine profile (zero velocity at both ends): the smooth test and
    benchmark trajectory that needs no planner."""
    ts = np.linspace(0.0, duration, n)
    s = (1 - np.cos(np.pi * ts / duration)) / 2
    ds = np.pi / (2 * duration) * np.sin(np.pi * ts / duration)
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    return Trajectory(list(joint_names), ts, q0 + np.outer(s, q1 - q0), np.outer(ds, q1 - q0), None)


def _matrix(rows: Sequence[Sequence[float]], n: int, what: str) -> np.ndarray | None:
    """(N, n) array, None when every row is empty (field not given); refuses ragged or partial fields."""
    lens = {len(r) for r in rows}
    if lens == {0}:
        return None
    if lens != {n}:
        raise TrajectoryRejected("shape", f"every point needs {n} {what} (got lengths {sorted(lens)})")
    try:
        return np.asarray(rows, dtype=float)
    except (TypeError, ValueError) as e:
        raise TrajectoryRejected("non_finite", f"{what} are not numbers: {e}") from e


def trajectory_from_lists(
    joint_names: Sequence[str],
    times: Sequence[float],
    positions: Sequence[Sequence[float]],
    velocities: Sequence[Sequence[float]] | None = None,
    accelerations: Sequence[Sequence[float]] | None = None,
) -> Trajectory:
    """Build a Trajectory from message-like lists (shape checks only; `validate_trajectory` checks the rest)."""
    n = len(joint_names)
    if len(positions) == 0:
        raise TrajectoryRejected("empty", "the trajectory has no points")
    if len(times) != len(positions):
        raise TrajectoryRejected("shape", "one time_from_start per point is needed")
    P = _matrix(positions, n, "positions")
    if P is None:
        raise TrajectoryRejected("shape", "points need positions")
    V = _matrix(velocities, n, "velocities") if velocities is not None else None
    A = _matrix(accelerations, n, "accelerations") if accelerations is not None else None
    try:
        T = np.asarray(times, dtype=float)
    except (TypeError, ValueError) as e:
        raise TrajectoryRejected("non_finite", f"times are not numbers: {e}") from e
    return Trajectory(list(joint_names), T, P, V, A)


def trajectory_from_json(d: dict[str, Any]) -> Trajectory:
    """From msg_schemas/joint_trajectory.json."""
    pts = d.get("points") or []
    return trajectory_from_lists(
        d.get("joint_names") or [],
        [p.get("time_from_start", float("nan")) for p in pts],
        [p.get("positions") or [] for p in pts],
        [p.get("velocities") or [] for p in pts],
        [p.get("accelerations") or [] for p in pts],
    )


def _first_violation(values: np.ndarray, bound: np.ndarray) -> tuple[int, int] | None:
    bad = np.argwhere(np.abs(values) > bound * (1 + LIMIT_SLACK) + 1e-9)
    return (int(bad[0][0]), int(bad[0][1])) if len(bad) else None


def validate_trajectory(
    traj: Trajectory,
    joint_names: Sequence[str],
    limits: Limits,
    current: np.ndarray | None,
    start_tolerance: float = 0.05,
) -> Trajectory:
    """The trajectory reordered to `joint_names`, or TrajectoryRejected with the first rule it breaks.

    `current` is the arm's measured position (None skips the continuity check: only for offline checks).
    The first point must lie within `start_tolerance` rad of it; a first point later than t = 0 is reached from
    `current` in that time, so that segment is held to the velocity limit too.
    """
    names = list(traj.joint_names)
    expected = list(joint_names)
    if len(set(names)) != len(names):
        raise TrajectoryRejected("joint_names", f"duplicate joint names in {names}")
    if set(names) != set(expected):
        missing = sorted(set(expected) - set(names))
        extra = sorted(set(names) - set(expected))
        raise TrajectoryRejected("joint_names", f"expected joints {expected}; missing {missing}, unknown {extra}")
    order = [names.index(n) for n in expected]
    P = traj.positions[:, order]
    V = traj.velocities[:, order] if traj.velocities is not None else None
    A = traj.accelerations[:, order] if traj.accelerations is not None else None
    T = traj.times
    for what, arr in (("time_from_start", T), ("positions", P), ("velocities", V), ("accelerations", A)):
        if arr is not None and not np.all(np.isfinite(arr)):
            idx = int(np.argwhere(~np.isfinite(np.atleast_2d(arr.T).T))[0][0])
            raise TrajectoryRejected("non_finite", f"point {idx}: {what} contains NaN or infinity")
    if T[0] < 0:
        raise TrajectoryRejected("time_order", f"point 0: time_from_start {T[0]:.4f} s is negative")
    dT = np.diff(T)
    if np.any(dT <= 0):
        i = int(np.argwhere(dT <= 0)[0][0]) + 1
        raise TrajectoryRejected(
            "time_order", f"point {i}: time_from_start {T[i]:.4f} s does not increase (previous {T[i - 1]:.4f} s)"
        )
    lo, hi = limits.lower, limits.upper
    bad = np.argwhere((P < lo - POSITION_LIMIT_TOL) | (P > hi + POSITION_LIMIT_TOL))
    if len(bad):
        i, j = (int(v) for v in bad[0])
        raise TrajectoryRejected(
            "position_limit",
            f"point {i}: {expected[j]} = {P[i, j]:.4f} rad is outside [{lo[j]:.4f}, {hi[j]:.4f}]",
        )
    vmax, amax = limits.velocity, limits.acceleration
    if V is not None and (v := _first_violation(V, vmax)):
        i, j = v
        raise TrajectoryRejected(
            "velocity_limit", f"point {i}: {expected[j]} velocity {V[i, j]:.4f} rad/s exceeds {vmax[j]:.4f}"
        )
    if len(T) > 1:  # the mean velocity between points cannot exceed the limit either
        Vmean = np.diff(P, axis=0) / dT[:, None]
        if v := _first_violation(Vmean, vmax):
            i, j = v
            raise TrajectoryRejected(
                "velocity_limit",
                f"points {i}-{i + 1}: {expected[j]} moves at {Vmean[i, j]:.4f} rad/s on average; limit {vmax[j]:.4f}",
            )
    if A is not None and (v := _first_violation(A, amax)):
        i, j = v
        raise TrajectoryRejected(
            "acceleration_limit",
            f"point {i}: {expected[j]} acceleration {A[i, j]:.4f} rad/s^2 exceeds {amax[j]:.4f}",
        )
    if V is not None and len(T) > 1:
        Amean = np.diff(V, axis=0) / dT[:, None]
        if v := _first_violation(Amean, amax):
            i, j = v
            raise TrajectoryRejected(
                "acceleration_limit",
                f"points {i}-{i + 1}: {expected[j]} changes velocity at {Amean[i, j]:.4f} rad/s^2; "
                f"limit {amax[j]:.4f}",
            )
    if current is not None:
        cur = np.asarray(current, float)
        gap = np.abs(P[0] - cur)
        if T[0] > 0:
            if v := _first_violation((P[0] - cur)[None] / T[0], vmax):
                j = v[1]
                raise TrajectoryRejected(
                    "discontinuity",
                    f"{expected[j]} must move {gap[j]:.4f} rad from the present state in {T[0]:.3f} s "
                    f"(faster than {vmax[j]:.4f} rad/s)",
                )
        elif np.any(gap > start_tolerance):
            j = int(np.argmax(gap))
            raise TrajectoryRejected(
                "discontinuity",
                f"point 0: {expected[j]} starts {gap[j]:.4f} rad from the present state "
                f"(tolerance {start_tolerance:.4f})",
            )
    return Trajectory(expected, T.copy(), P, V, A)


def sample(traj: Trajectory, t: float, start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(position, velocity) of the reference at time t: cubic Hermite between points (velocities from the message,
    or zero at the ends and finite differences inside when it has none). Before the first point the reference
    blends from `start` (the state at the start of execution)."""
    T, P = traj.times, traj.positions
    V = traj.velocities if traj.velocities is not None else _fd_velocities(traj)
    if start is not None and T[0] > 0:
        T = np.concatenate([[0.0], T])
        P = np.vstack([start, P])
        V = np.vstack([np.zeros(P.shape[1]), V])
    if t <= T[0]:
        return P[0].copy(), np.zeros(P.shape[1]) if t < T[0] else V[0].copy()
    if t >= T[-1]:
        return P[-1].copy(), np.zeros(P.shape[1])
    k = int(np.searchsorted(T, t, side="right")) - 1
    h = T[k + 1] - T[k]
    s = (t - T[k]) / h
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    q = h00 * P[k] + h10 * h * V[k] + h01 * P[k + 1] + h11 * h * V[k + 1]
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    dq = (d00 * P[k] + d10 * h * V[k] + d01 * P[k + 1] + d11 * h * V[k + 1]) / h
    return q, dq


def _fd_velocities(traj: Trajectory) -> np.ndarray:
    P, T = traj.positions, traj.times
    V = np.zeros_like(P)
    if len(T) > 2:
        V[1:-1] = (P[2:] - P[:-2]) / (T[2:] - T[:-2])[:, None]
    return V
