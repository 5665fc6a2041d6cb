"""Trajectories: limits hold on every one returned, durations against the time-optimal bound, Ruckig stays straight."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.planning.trajectory import (
    Trajectory, check_limits, rest_to_rest_time, ruckig_segment, segments_rest_to_rest, time_optimal,
)

CELL = CellConfig.load()
LIM = CELL.limits


def random_path(rng, n):
    lo, hi = np.maximum(LIM.lower, -2.0), np.minimum(LIM.upper, 2.0)
    return rng.uniform(lo, hi, (n, 6))


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 6))
def test_time_optimal_within_limits(seed, n):
    path = random_path(np.random.default_rng(seed), n)
    traj = time_optimal(path, LIM, dt=0.01)
    assert not check_limits(traj, LIM)
    assert np.allclose(traj.q[0], path[0]) and np.allclose(traj.q[-1], path[-1])
    assert np.allclose(traj.qd[-1], 0) and traj.duration >= traj.bound - 1e-9
    assert traj.duration <= 1.10 * traj.bound  # little safety scaling on top of the optimum, even for wild paths


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000))
def test_ruckig_segments_within_limits_and_straight(seed):
    path = random_path(np.random.default_rng(seed), 3)
    traj = segments_rest_to_rest(path, LIM, dt=0.01)
    assert not check_limits(traj, LIM, check_jerk=True)
    # phase synchronisation: every sample of the first segment lies on the segment
    seg = ruckig_segment(path[0], path[1], LIM, dt=0.01)
    d = path[1] - path[0]
    s = (seg.q - path[0]) @ d / (d @ d)
    assert np.allclose(seg.q, path[0] + np.outer(s, d), atol=1e-6)
    assert seg.duration >= seg.bound - 1e-9  # jerk limits cost time over the bang-bang bound


def test_check_limits_catches_violations():
    path = np.array([np.zeros(6), [0.5, 0.5, -0.5, 0.5, 0.5, 0.5]])
    traj = time_optimal(path, LIM)
    fast = Trajectory(traj.t / 2, traj.q, traj.qd * 2, traj.qdd * 4, traj.bound)
    assert any("velocity" in b or "acceleration" in b for b in check_limits(fast, LIM))
    out = Trajectory(traj.t, traj.q + 10, traj.qd, traj.qdd, traj.bound)
    assert "position outside limits" in check_limits(out, LIM)


def test_rest_to_rest_time():
    assert rest_to_rest_time(0.0, 3.14, 10.0) == 0.0
    assert rest_to_rest_time(0.1, 3.14, 10.0) == pytest.approx(2 * np.sqrt(0.01))
    assert rest_to_rest_time(3.0, 3.0, 10.0) == pytest.approx(1.0 + 0.3)


def test_json_matches_schema():
    from m2s_ros.core.schemas import validate

    traj = time_optimal(np.array([np.zeros(6), [0.3, 0.3, -0.3, 0.3, 0.3, 0.3]]), LIM)
    validate(traj.to_json(CELL.arms["left_arm"].joint_names), "joint_trajectory")
