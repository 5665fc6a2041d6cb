"""Jerk-limited online tracking (Ruckig) of a moving reference at the control rate.

Ruckig's PyPI edition is used state to state only: each control cycle the tracker's state chases the reference
sample (position and velocity) under the xArm6 velocity, acceleration and jerk limits, and one cycle of that
time-optimal motion is the setpoint sent to the arm.
"""
from __future__ import annotations

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from m2s_ros.core.cell_config import Limits


class JerkLimitedTracker:
    """Setpoint generator: `reset(q)` at the present state, then `update(q_ref, dq_ref)` once per cycle."""

    def __init__(self, limits: Limits, dt: float, dofs: int = 6):
        if dt <= 0:
            raise ValueError("control period must be positive")
        self.dt = float(dt)
        self.dofs = dofs
        self.limits = limits
        self._otg = Ruckig(dofs, self.dt)
        self._inp = InputParameter(dofs)
        self._out = OutputParameter(dofs)
        self._inp.max_velocity = limits.velocity.tolist()
        self._inp.max_acceleration = limits.acceleration.tolist()
        self._inp.max_jerk = limits.jerk.tolist()
        self.reset(np.zeros(dofs))

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        self._inp.current_position = np.asarray(q, float).tolist()
        self._inp.current_velocity = (np.zeros(self.dofs) if dq is None else np.asarray(dq, float)).tolist()
        self._inp.current_acceleration = [0.0] * self.dofs

    @property
    def position(self) -> np.ndarray:
        return np.array(self._inp.current_position)

    @property
    def velocity(self) -> np.ndarray:
        return np.array(self._inp.current_velocity)

    def update(self, q_ref: np.ndarray, dq_ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
        """One control cycle toward the reference state; (position, velocity, reached)."""
        q_ref = np.clip(np.asarray(q_ref, float), self.limits.lower, self.limits.upper)
        dq_ref = np.zeros(self.dofs) if dq_ref is None else np.asarray(dq_ref, float)
        # a reference velocity beyond the limit would make the target state infeasible
        dq_ref = np.clip(dq_ref, -self.limits.velocity, self.limits.velocity)
        self._inp.target_position = q_ref.tolist()
        self._inp.target_velocity = dq_ref.tolist()
        self._inp.target_acceleration = [0.0] * self.dofs
        res = self._otg.update(self._inp, self._out)
        if res not in (Result.Working, Result.Finished):
            # never jump: fall back to a velocity-clipped step toward the reference
            step = np.clip(q_ref - self.position, -self.limits.velocity * self.dt, self.limits.velocity * self.dt)
            q = self.position + step
            self.reset(q, step / self.dt)
            return q, step / self.dt, False
        self._out.pass_to_input(self._inp)
        return np.array(self._out.new_position), np.array(self._out.new_velocity), res == Result.Finished

    def hold(self) -> np.ndarray:
        """Stop the generator where it is (zero velocity and acceleration); returns the held position."""
        q = self.position
        self.reset(q)
        return q
