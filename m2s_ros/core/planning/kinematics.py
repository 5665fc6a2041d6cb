"""xArm6 kinematics with pinocchio: one model per arm, in world coordinates.

The model is pybullet_data's `xarm/xarm6_with_gripper.urdf` (the one the simulator loads), so planner and simulator
share their geometry. Joints are mapped by name: the cell's `left_joint3` is the URDF's `joint3`; the gripper's six
linkage joints follow `drive_joint` (the URDF's mimic joints, multiplier 1). The arm base transform from
config/cell.yaml is folded into the model's root placements, so `data.oMf` is already in the world frame.

Tool frame ("tool"): `tool_offset` (0.172 m) past the gripper base along its z axis; z is the approach direction,
y the closing direction of the fingers (the fingers sit at +-y of the gripper base).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pinocchio as pin

from m2s_ros.core.cell_config import ArmConfig, CellConfig, Limits

log = logging.getLogger(__name__)

ARM_JOINTS = [f"joint{i}" for i in range(1, 7)]
GRIPPER_JOINTS = [
    "drive_joint", "left_finger_joint", "left_inner_knuckle_joint",
    "right_inner_knuckle_joint", "right_outer_knuckle_joint", "right_finger_joint",
]
GRIPPER_BASE = "xarm_gripper_base_link"
GRIPPER_MAX_OPENING = 0.085  # metres between the finger pads at drive 0 (open)


def xarm_urdf_path() -> Path:
    """pybullet_data's xArm6 + gripper URDF (the simulator's model)."""
    import pybullet_data

    p = Path(pybullet_data.getDataPath()) / "xarm" / "xarm6_with_gripper.urdf"
    if not p.exists():
        raise FileNotFoundError(f"{p} not found (pybullet_data without the xarm folder?)")
    return p


def gripper_drive_for_width(width: float, limits: Limits) -> float:
    """Drive-joint value whose finger opening is about `width` (linear approximation of the linkage)."""
    frac = 1.0 - float(np.clip(width / GRIPPER_MAX_OPENING, 0.0, 1.0))
    return limits.gripper_open + frac * (limits.gripper_closed - limits.gripper_open)


@dataclass
class IKResult:
    q: np.ndarray | None
    reason: str = ""  # "" on success, else "no_ik" (no seed converged) or "ik_invalid" (all solutions rejected)
    n_solutions: int = 0


class ArmKinematics:
    """FK and IK of one xArm6 in the world frame."""

    def __init__(self, arm: ArmConfig, limits: Limits, tool_offset: float, urdf: str | Path | None = None) -> None:
        self.arm = arm
        self.name = arm.name
        self.limits = limits
        self.lower = np.asarray(limits.lower, float)
        self.upper = np.asarray(limits.upper, float)
        self.urdf = Path(urdf) if urdf else xarm_urdf_path()
        self.model = pin.buildModelFromUrdf(str(self.urdf))
        T_base = pin.SE3(np.asarray(arm.base, float))
        # Fold the base transform into everything hanging off the universe: joint1 and the fixed frames/geometry.
        for jid in range(1, self.model.njoints):
            if self.model.parents[jid] == 0:
                self.model.jointPlacements[jid] = T_base * self.model.jointPlacements[jid]
        for f in self.model.frames:
            if f.parentJoint == 0 and f.name != "universe":
                f.placement = T_base * f.placement
        self.T_world_base = np.asarray(arm.base, float)
        self.arm_q_idx = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in ARM_JOINTS])
        self.grip_q_idx = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in GRIPPER_JOINTS])
        self.arm_v_idx = np.array([self.model.joints[self.model.getJointId(n)].idx_v for n in ARM_JOINTS])
        gb = self.model.getFrameId(GRIPPER_BASE)
        self.tool_offset = float(tool_offset)
        tool_pl = self.model.frames[gb].placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, self.tool_offset]))
        self.tool_frame = self.model.addFrame(
            pin.Frame("tool", self.model.frames[gb].parentJoint, gb, tool_pl, pin.FrameType.OP_FRAME))
        self.data = self.model.createData()
        self.joint_names = list(arm.joint_names)
        # Joints whose range spans more than a turn: q and q +- 2 pi are the same pose, so IK may pick either.
        self.wraps = (self.upper - self.lower) > 2 * np.pi + 1e-6

    @staticmethod
    def for_cell(cell: CellConfig, arm_name: str) -> "ArmKinematics":
        return ArmKinematics(cell.arms[arm_name], cell.limits, cell.tool_offset)

    # -- configuration helpers -------------------------------------------------------------------------------------
    def full_q(self, q_arm: Sequence[float], gripper: float = 0.0) -> np.ndarray:
        """Pinocchio configuration from the six arm joints (cell order) and the gripper drive value."""
        q = np.zeros(self.model.nq)
        q[self.arm_q_idx] = q_arm
        q[self.grip_q_idx] = gripper
        return q

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    # -- forward kinematics ----------------------------------------------------------------------------------------
    def fk(self, q_arm: Sequence[float], frame: str = "tool") -> np.ndarray:
        """T_world_frame (4x4) at the arm configuration."""
        fid = self.tool_frame if frame == "tool" else self.model.getFrameId(frame)
        pin.forwardKinematics(self.model, self.data, self.full_q(q_arm))
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous.copy()

    # -- inverse kinematics ----------------------------------------------------------------------------------------
    def _solve(self, T_target: pin.SE3, q0: np.ndarray, max_iter: int, pos_tol: float, rot_tol: float) -> np.ndarray | None:
        """Damped least squares on the tool's local 6D error, clamped to the joint limits every step."""
        m, d = self.model, self.data
        qa = np.clip(np.asarray(q0, float), self.lower, self.upper)
        q = self.full_q(qa)
        damp = 1e-6
        for it in range(max_iter):
            pin.forwardKinematics(m, d, q)
            oMt = pin.updateFramePlacement(m, d, self.tool_frame)
            err = pin.log6(oMt.actInv(T_target)).vector
            pe = np.linalg.norm(err[:3])
            if pe < pos_tol and np.linalg.norm(err[3:]) < rot_tol:
                return q[self.arm_q_idx].copy()
            if it == 40 and pe > 0.02:  # stuck far away (a joint limit or out of reach): give up on this seed
                return None
            J = pin.computeFrameJacobian(m, d, q, self.tool_frame, pin.ReferenceFrame.LOCAL)[:, self.arm_v_idx]
            J = -pin.Jlog6(oMt.actInv(T_target).inverse()) @ J
            dq = -J.T @ np.linalg.solve(J @ J.T + damp * np.eye(6), err)
            step = np.linalg.norm(dq)
            if step > 0.5:  # keep steps small so the linearisation holds far from the target
                dq *= 0.5 / step
            qa = np.clip(q[self.arm_q_idx] + dq, self.lower, self.upper)
            q[self.arm_q_idx] = qa
        return None

    def solve_local(self, T_world_tool: np.ndarray, q_seed: Sequence[float], max_iter: int = 60) -> np.ndarray | None:
        """IK from one seed only (for following a path: stays on the seed's branch), None if it does not converge."""
        return self._solve(pin.SE3(np.asarray(T_world_tool, float)), np.asarray(q_seed, float), max_iter, 1e-4, 1e-3)

    def nearest_equivalent(self, q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        """q with the wrapping joints shifted by multiples of 2 pi towards q_ref, staying within limits."""
        q = np.asarray(q, float).copy()
        for i in np.flatnonzero(self.wraps):
            for k in (-2, -1, 1, 2):
                c = q[i] + k * 2 * np.pi
                if self.lower[i] <= c <= self.upper[i] and abs(c - q_ref[i]) < abs(q[i] - q_ref[i]):
                    q[i] = c
        return q

    def ik(
        self,
        T_world_tool: np.ndarray,
        q_current: Sequence[float],
        *,
        n_seeds: int = 8,
        seed: int = 0,
        max_iter: int = 150,
        pos_tol: float = 1e-4,
        rot_tol: float = 1e-3,
        accept: Callable[[np.ndarray], bool] | None = None,
        extra_seeds: Sequence[Sequence[float]] = (),
    ) -> IKResult:
        """IK within joint limits from several seeds; the accepted solution nearest to `q_current`.

        Seeds: the current configuration, `extra_seeds`, home, then random ones. `accept` (e.g. a collision check)
        filters solutions. Stops early once a solution close to the current configuration is found.
        """
        q_cur = np.asarray(q_current, float)
        T = pin.SE3(np.asarray(T_world_tool, float))
        rng = np.random.default_rng(seed)
        seeds = [q_cur, *[np.asarray(s, float) for s in extra_seeds], np.asarray(self.arm.home, float)]
        lo = np.maximum(self.lower, -np.pi)
        hi = np.minimum(self.upper, np.pi)
        seeds += [rng.uniform(lo, hi) for _ in range(max(0, n_seeds - len(seeds)))]
        best, best_d, found, rejected = None, np.inf, 0, 0
        for i, s in enumerate(seeds):
            q = self._solve(T, s, max_iter, pos_tol, rot_tol)
            if q is None:
                continue
            q = self.nearest_equivalent(q, q_cur)
            if accept is not None and not accept(q):
                rejected += 1
                continue
            found += 1
            d = float(np.linalg.norm(q - q_cur))
            if d < best_d:
                best, best_d = q, d
            if i == 0 and found:  # the current configuration converged: the nearest branch already
                break
        if best is None:
            return IKResult(None, "ik_invalid" if rejected else "no_ik", 0)
        return IKResult(best, "", found)
