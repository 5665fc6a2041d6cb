"""Trajectory validation: every rule broken once is refused with its reason; a good trajectory passes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.drivers.trajectory_validation import (TrajectoryRejected, sample, trajectory_from_json,
                                                        trajectory_from_lists, validate_trajectory)
from m2s_ros.core.schemas import validate

CELL = CellConfig.load()
NAMES = CELL.arms["left_arm"].joint_names
HOME = CELL.arms["left_arm"].home
LIM = CELL.limits


def good_json() -> dict:
    q1 = HOME + np.array([0.2, 0.1, -0.1, 0.2, -0.1, 0.3])
    return {
        "schema": "joint_trajectory",
        "joint_names": list(NAMES),
        "points": [
            {"positions": HOME.tolist(), "velocities": [0.0] * 6, "time_from_start": 0.0},
            {"positions": ((HOME + q1) / 2).tolist(), "velocities": [0.2] * 6, "time_from_start": 0.5},
            {"positions": q1.tolist(), "velocities": [0.0] * 6, "time_from_start": 1.0},
        ],
    }


def check(d: dict, current=HOME):
    return validate_trajectory(trajectory_from_json(d), NAMES, LIM, current)


def rejected(d: dict, current=HOME) -> TrajectoryRejected:
    with pytest.raises(TrajectoryRejected) as e:
        check(d, current)
    return e.value


def test_good_trajectory_passes_and_matches_schema():
    d = good_json()
    validate(d, "joint_trajectory")
    t = check(d)
    assert t.duration == 1.0 and t.positions.shape == (3, 6)


def test_joint_order_is_mapped_by_name():
    d = good_json()
    perm = [5, 4, 3, 2, 1, 0]
    d["joint_names"] = [NAMES[i] for i in perm]
    for pt in d["points"]:
        pt["positions"] = [pt["positions"][i] for i in perm]
        pt["velocities"] = [pt["velocities"][i] for i in perm]
    t = check(d)
    np.testing.assert_allclose(t.positions[0], HOME)


def test_wrong_joint_names():
    d = good_json()
    d["joint_names"][0] = "right_joint1"
    e = rejected(d)
    assert e.code == "joint_names" and "right_joint1" in e.reason


def test_duplicate_joint_names():
    d = good_json()
    d["joint_names"][1] = d["joint_names"][0]
    assert rejected(d).code == "joint_names"


def test_non_finite_position():
    d = good_json()
    d["points"][1]["positions"][2] = math.nan
    e = rejected(d)
    assert e.code == "non_finite" and "point 1" in e.reason


def test_position_limit():
    d = good_json()
    d["points"][2]["positions"][2] = LIM.upper[2] + 0.1  # joint 3 upper limit 0.19198
    e = rejected(d)
    assert e.code == "position_limit" and "left_joint3" in e.reason


def test_velocity_limit_given():
    d = good_json()
    d["points"][1]["velocities"][0] = LIM.velocity[0] * 1.5
    e = rejected(d)
    assert e.code == "velocity_limit" and "left_joint1" in e.reason


def test_velocity_limit_implied_by_positions():
    d = good_json()
    for pt in d["points"]:
        pt.pop("velocities")
    d["points"][2]["time_from_start"] = 0.51  # 0.5 -> 0.51 s for a 0.15 rad step: 15 rad/s
    e = rejected(d)
    assert e.code == "velocity_limit" and "average" in e.reason


def test_acceleration_limit_given():
    d = good_json()
    for pt in d["points"]:
        pt["accelerations"] = [0.0] * 6
    d["points"][1]["accelerations"][4] = -LIM.acceleration[4] * 2
    e = rejected(d)
    assert e.code == "acceleration_limit" and "left_joint5" in e.reason


def test_acceleration_limit_implied_by_velocities():
    d = good_json()
    d["points"][1]["velocities"] = [3.0] * 6  # 0 -> 3 rad/s in 0.5 s is 6 rad/s^2: fine; in 0.1 s is not
    d["points"][1]["time_from_start"] = 0.1
    d["points"][1]["positions"] = (HOME + 0.01).tolist()
    e = rejected(d)
    assert e.code == "acceleration_limit"


def test_discontinuity_with_present_state():
    e = rejected(good_json(), current=HOME + np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0]))
    assert e.code == "discontinuity" and "left_joint4" in e.reason


def test_first_point_later_than_zero_must_be_reachable_in_time():
    d = good_json()
    d["points"] = d["points"][2:]
    d["points"][0]["time_from_start"] = 0.05  # 0.3 rad in 0.05 s
    assert rejected(d).code == "discontinuity"
    d["points"][0]["time_from_start"] = 1.0
    check(d)  # slow enough


def test_times_must_increase():
    d = good_json()
    d["points"][2]["time_from_start"] = 0.5
    e = rejected(d)
    assert e.code == "time_order" and "point 2" in e.reason


def test_ragged_points_refused():
    d = good_json()
    d["points"][1]["positions"] = d["points"][1]["positions"][:5]
    assert rejected(d).code == "shape"


def test_empty_refused():
    with pytest.raises(TrajectoryRejected) as e:
        trajectory_from_lists(NAMES, [], [])
    assert e.value.code == "empty"


def test_sample_hits_points_and_is_smooth():
    t = check(good_json())
    for i, ti in enumerate(t.times):
        q, dq = sample(t, float(ti))
        np.testing.assert_allclose(q, t.positions[i], atol=1e-12)
    q_end, dq_end = sample(t, 5.0)
    np.testing.assert_allclose(q_end, t.goal)
    assert np.all(dq_end == 0)
    qs = np.array([sample(t, s)[0] for s in np.linspace(0, 1, 201)])
    assert np.max(np.abs(np.diff(qs, axis=0))) < 0.01  # no jumps


def test_a_point_the_planner_accepts_at_a_limit_is_accepted_by_the_driver():
    """The planner and the driver share one tolerance: an arm holding still 0.5 urad past a limit (spline round-off)
    is accepted; 0.1 rad past it is not."""
    from m2s_ros.core.cell_config import POSITION_LIMIT_TOL

    q = HOME.copy()
    q[2] = LIM.lower[2] - 0.5 * POSITION_LIMIT_TOL
    d = good_json()
    for k, p in enumerate(d["points"]):
        p["positions"], p["velocities"] = q.tolist(), [0.0] * 6
    check(d, current=q)
    q[2] = LIM.lower[2] - 0.1
    for p in d["points"]:
        p["positions"] = q.tolist()
    assert rejected(d, current=q).code == "position_limit"
