"""The driver control loop on the in-process sim backend: tracking, refusal (nothing moves), stop, tracker limits."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.drivers.base import DriverState
from m2s_ros.core.drivers.controller import ArmController
from m2s_ros.core.drivers.sim import SimBackend, WorldTransport
from m2s_ros.core.drivers.tracking import JerkLimitedTracker
from m2s_ros.core.drivers.trajectory_validation import TrajectoryRejected, cosine_move
from m2s_ros.core.sim.world import CellWorld

CELL = CellConfig.load()
ARM = CELL.arms["left_arm"]


@pytest.fixture()
def rig():
    world = CellWorld(CELL)
    lock = threading.Lock()
    running = threading.Event()
    running.set()

    def stepper():  # real-time physics, as cell_sim runs it
        t0, n = time.monotonic(), 0
        while running.is_set():
            with lock:
                world.step(1)
            n += 1
            delay = t0 + n * world.dt - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    th = threading.Thread(target=stepper, daemon=True)
    th.start()
    ctl = ArmController(SimBackend(ARM.joint_names, CELL.limits, WorldTransport(world, "left_arm", lock)),
                        CELL.limits, control_hz=100.0)
    ctl.start()
    yield world, lock, ctl
    ctl.shutdown()
    running.clear()
    th.join(timeout=2)
    world.close()


def _held_still(world, lock, wait: float = 0.3) -> np.ndarray:
    """The left arm's joints after `wait` and again `wait` later: asserts it did not move between (holding)."""
    time.sleep(wait)
    with lock:
        q_a = world.joint_states("left_arm").positions.copy()
    time.sleep(wait)
    with lock:
        q_b = world.joint_states("left_arm").positions.copy()
    assert np.max(np.abs(q_b - q_a)) < 1e-3, (q_a, q_b)
    return q_b


def smooth(q0, q1, T=1.0, n=11):
    return cosine_move(ARM.joint_names, q0, q1, T, n)


def test_execute_reaches_goal(rig):
    world, lock, ctl = rig
    q1 = ARM.home + np.array([0.4, 0.2, -0.2, 0.3, -0.3, 0.5])
    r = ctl.execute(smooth(ARM.home, q1))
    assert r.ok and r.final_error < 0.01 and r.max_tracking_error < 0.2
    with lock:
        np.testing.assert_allclose(world.joint_states("left_arm").positions, q1, atol=0.01)
    st = ctl.loop_stats()
    assert st["count"] > 50 and abs(st["mean"] - 0.01) < 0.003


def test_refused_trajectory_moves_nothing(rig):
    world, lock, ctl = rig
    bad = ARM.home.copy()
    bad[1] = 3.0  # beyond joint 2's limit
    with pytest.raises(TrajectoryRejected) as e:
        ctl.execute(smooth(ARM.home, bad))
    assert e.value.code == "position_limit"
    time.sleep(0.2)
    with lock:
        np.testing.assert_allclose(world.joint_states("left_arm").positions, ARM.home, atol=1e-3)
    assert not ctl.busy()


def test_stop_halts_within_a_cycle(rig):
    world, lock, ctl = rig
    q1 = ARM.home + np.array([1.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    done = {}
    th = threading.Thread(target=lambda: done.setdefault("r", ctl.execute(smooth(ARM.home, q1, T=2.0))))
    th.start()
    time.sleep(0.6)
    latency = ctl.stop()
    th.join(timeout=3)
    assert latency <= 2 * ctl.dt + 0.01  # acted on at the next control cycle
    assert done["r"].stopped and not done["r"].ok and ctl.state == DriverState.STOPPED
    time.sleep(0.2)
    q_b = _held_still(world, lock)  # holding still, short of the goal
    assert abs(q_b[0] - q1[0]) > 0.2
    # and a new trajectory from where it stopped is accepted
    r = ctl.execute(smooth(q_b, ARM.home))
    assert r.ok


def test_tracker_respects_limits():
    dt = 0.01
    tr = JerkLimitedTracker(CELL.limits, dt)
    tr.reset(np.zeros(6))
    target = np.array([2.0, -1.0, -1.5, 3.0, 1.0, -2.0])
    qs, vs = [], []
    for _ in range(600):
        q, v, reached = tr.update(target)
        qs.append(q)
        vs.append(v)
        if reached:
            break
    assert reached
    np.testing.assert_allclose(qs[-1], target, atol=1e-6)
    V = np.array(vs)
    A = np.diff(V, axis=0) / dt
    assert np.all(np.abs(V) <= CELL.limits.velocity + 1e-6)
    assert np.all(np.abs(A) <= CELL.limits.acceleration + 1e-3)
    J = np.diff(A, axis=0) / dt
    assert np.all(np.abs(J) <= CELL.limits.jerk * 1.05)


def test_lost_state_aborts_execution(rig):
    world, lock, ctl = rig
    transport = ctl.backend.transport
    real = transport.latest_state
    frozen = {}

    def stale():
        r = frozen.setdefault("r", real())
        return r  # the stamp stops advancing: the sim went away

    q1 = ARM.home + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("r", ctl.execute(smooth(ARM.home, q1, T=2.0))))
    th.start()
    time.sleep(0.3)
    transport.latest_state = stale
    th.join(timeout=3)
    assert not out["r"].ok and "lost" in out["r"].message
    assert ctl.status_json()["error"]["code"] == "no_state"
    transport.latest_state = real  # state back: the driver recovers by itself
    time.sleep(0.1)
    assert ctl.state == DriverState.IDLE


@pytest.mark.parametrize("torques", [True, False])
def test_guarded_move_holds_where_it_meets_the_table(rig, torques):
    """An insertion is executed guarded: a guarded move that meets nothing reaches its goal; driven into the table,
    the arm stops where it is resisted and holds (ok, contact) instead of pressing on. Contact is read from the
    joint torques, or, on a backend without them, from the arm stalling behind its reference."""
    world, lock, ctl = rig
    if not torques:
        transport = ctl.backend.transport
        real = transport.latest_state

        def without_torques():
            r = real()
            r.efforts = None
            return r

        transport.latest_state = without_torques
    above = ARM.home + np.array([0.1, 0.1, 0.0, 0.0, 0.0, 0.0])
    r = ctl.execute(smooth(ARM.home, above, T=4.0, n=21), guarded=True)
    assert r.ok and not r.contact and r.final_error < 0.01, r
    into_table = ARM.home + np.array([0.1, 1.1, 0.0, 0.0, 0.0, 0.0])  # the tool 4 cm below the table top
    r = ctl.execute(smooth(above, into_table, T=8.0, n=41), guarded=True)
    assert r.ok and r.contact and ("torque" in r.message) == torques, r
    time.sleep(0.5)
    with lock:
        q_a = world.joint_states("left_arm").positions.copy()
    assert into_table[1] - q_a[1] > 0.05  # stopped short of the goal
    time.sleep(0.3)
    with lock:
        q_b = world.joint_states("left_arm").positions.copy()
    assert abs(q_b[1] - q_a[1]) < 1e-3  # and holds there: no further push towards the goal


def test_a_guarded_move_held_short_unread_holds_where_it_was_stopped(rig):
    """Resisted in a way the stall test does not read (here it reads nothing), a guarded move does not end as a
    failure pressing on: after the settle time it holds where it stands and reports contact."""
    world, lock, ctl = rig
    above = ARM.home + np.array([0.1, 0.1, 0.0, 0.0, 0.0, 0.0])
    assert ctl.execute(smooth(ARM.home, above, T=4.0, n=21)).ok
    ctl._stalled = lambda *a: (False, "")
    into_table = ARM.home + np.array([0.1, 1.1, 0.0, 0.0, 0.0, 0.0])  # the tool 4 cm below the table top
    r = ctl.execute(smooth(above, into_table, T=4.0, n=21), guarded=True)
    assert r.ok and r.contact and "short of the goal" in r.message and r.final_error > ctl.goal_tolerance, r
    q_b = _held_still(world, lock)  # it holds where it was stopped
    r = ctl.execute(smooth(q_b, above, T=3.0, n=16))  # and it moves off again
    assert r.ok, r
    r = ctl.execute(smooth(above, into_table, T=4.0, n=21))  # unguarded, the same move is a failure
    assert not r.ok and "goal not reached" in r.message
