"""The simulated cell: a table, two xArm6 arms with grippers, the parts and an RGB-D scene camera (PyBullet).

ROS-free: the `cell_sim` node wraps it. Every number (base poses, camera, limits, masses) comes from `CellConfig`.
Frames: `world` at the table-top centre, z up; a part's pose is `T_world_mesh` (the frame its OBJ is stored in).

Simulation aids (documented, not physics): the grasp assist holds a part that is between the fingers of a closing
gripper with a fixed constraint until the gripper opens, and `fasten` joins a placed part to another with a fixed
constraint (the paper left insertion to a person). With the item's design set (`set_design`), the world judges every
insertion: a part within the capture range of a design-consistent pose relative to what it joins is pulled to that
pose and fastened there; otherwise `fasten` raises `OffTarget` and nothing is fastened.
"""
from __future__ import annotations

import hashlib
import logging
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
import pybullet_data

from m2s_ros.core.camera import gl_matrices, render_rgbd
from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import invert, make_pose, pose_to_pq
from m2s_ros.core.mesh import load_mesh
from m2s_ros.core.perception.depth_noise import apply_depth_noise
from m2s_ros.core.sim.design import Capture, Design, Judgement

log = logging.getLogger(__name__)

ARM_URDF = "xarm/xarm6_with_gripper.urdf"
ARM_JOINTS = [f"joint{i}" for i in range(1, 7)]
GRIPPER_JOINTS = [
    "drive_joint",
    "left_finger_joint",
    "left_inner_knuckle_joint",
    "right_outer_knuckle_joint",
    "right_finger_joint",
    "right_inner_knuckle_joint",
]
# Linkage links that touch in every gripper opening (measured): excluded from self-collision.
ALWAYS_TOUCHING = [
    ("left_outer_knuckle", "left_inner_knuckle"),
    ("left_finger", "left_inner_knuckle"),
    ("right_outer_knuckle", "right_inner_knuckle"),
    ("right_finger", "right_inner_knuckle"),
]
FINGER_LINKS = ("left_finger", "right_finger")
GRIPPER_BASE_LINK = "xarm_gripper_base_link"
FLOOR_Z = -0.75  # a floor under the table so dropped parts come to rest somewhere visible

# Shared per-process palette so parts keep their colour across resets (index-based, not seed-based).
_PALETTE = np.array(
    [
        [0.90, 0.60, 0.20], [0.25, 0.55, 0.85], [0.40, 0.75, 0.35], [0.85, 0.35, 0.40], [0.65, 0.45, 0.80],
        [0.95, 0.85, 0.30], [0.30, 0.80, 0.80], [0.70, 0.55, 0.40], [0.55, 0.55, 0.55], [0.95, 0.55, 0.75],
    ]
)


def default_cache_dir() -> Path:
    """Where convex decompositions are cached ($M2S_CACHE, else ~/.cache/m2s_ros)."""
    return Path(os.environ.get("M2S_CACHE", Path.home() / ".cache" / "m2s_ros")) / "collision"


_VHACD_SCRIPT = (
    "import sys, pybullet as p; "
    "p.vhacd(sys.argv[1], sys.argv[2], sys.argv[3], resolution=50000, maxNumVerticesPerCH=64)"
)


def collision_mesh(mesh_path: str | Path, cache_dir: str | Path | None = None, timeout: float = 300.0) -> Path:
    """The collision file for a mesh: the mesh itself when convex, else its convex decomposition (PyBullet VHACD),
    cached by content hash. VHACD runs in a child process: it holds the GIL for seconds, which would stall a
    physics loop running beside it. No physics client is needed, so callers may prepare meshes outside any lock."""
    mesh_path = Path(mesh_path)
    cache = Path(cache_dir) if cache_dir else default_cache_dir()
    key = hashlib.sha1(mesh_path.read_bytes()).hexdigest()[:16]
    out = cache / f"{key}_vhacd.obj"
    if out.exists():
        return out
    mesh = load_mesh(mesh_path)
    if mesh.is_volume and mesh.is_convex:
        return mesh_path
    cache.mkdir(parents=True, exist_ok=True)
    log.info("convex decomposition of %s (cached as %s)", mesh_path, out)
    tmp = out.with_suffix(f".{os.getpid()}.tmp.obj")
    try:
        subprocess.run([sys.executable, "-c", _VHACD_SCRIPT, str(mesh_path), str(tmp), str(out.with_suffix(".log"))],
                       check=True, timeout=timeout, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except (subprocess.SubprocessError, OSError) as e:
        log.warning("convex decomposition failed for %s (%s); colliding with its convex hull", mesh_path, e)
        return mesh_path
    if not tmp.exists() or tmp.stat().st_size == 0:
        log.warning("convex decomposition of %s is empty; colliding with its convex hull", mesh_path)
        return mesh_path
    tmp.replace(out)  # atomic: a parallel process never reads a half-written file
    return out


@dataclass
class ArmState:
    """Measured state of one arm: six joints (rad, rad/s, N m) and the gripper drive joint."""

    positions: np.ndarray
    velocities: np.ndarray
    efforts: np.ndarray
    gripper: float  # drive joint angle, rad (0 open .. gripper_closed)
    gripper_fraction: float  # 0 open .. 1 closed
    holding: str | None = None  # part held by the grasp assist


@dataclass
class _Arm:
    name: str
    uid: int
    joints: list[int]
    gripper_joints: list[int]
    links: dict[str, int]
    gripper_target: float = 0.0
    hold_part: str | None = None
    hold_cid: int | None = None


@dataclass
class _Part:
    id: str
    index: int
    uid: int
    mesh: str
    T_mesh_com: np.ndarray  # the body's inertial frame in the mesh frame (pybullet reports COM poses)
    static: bool
    joints: dict[str, int] = field(default_factory=dict)  # fastened to (part id | "world") -> constraint id

    @property
    def fastened_to(self) -> str | None:
        """The first thing this part was fastened to (None when free)."""
        return next(iter(self.joints), None)
    extra: dict[str, Any] = field(default_factory=dict)


class OffTarget(ValueError):
    """A fastening the design does not allow: the part is not within the capture range of a design pose."""

    def __init__(self, judgement: Judgement):
        super().__init__(judgement.message())
        self.judgement = judgement


class CellWorld:
    """PyBullet world of the cell. One instance owns one physics client."""

    def __init__(
        self,
        cell: CellConfig,
        gui: bool = False,
        seed: int | None = None,
        physics_hz: float = 240.0,
        cache_dir: str | Path | None = None,
        grasp_assist: bool = True,
    ):
        self.cell = cell
        self.dt = 1.0 / float(physics_hz)
        self.cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
        self.grasp_assist = grasp_assist
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("could not connect to the PyBullet physics server")
        self._gui = gui
        self.arms: dict[str, _Arm] = {}
        self.parts: dict[str, _Part] = {}
        self._uid_to_index: dict[int, int] = {}
        self._next_index = 0
        self.parts_version = 0  # bumps whenever the set of parts changes (the render mirror rebuilds then)
        self.seed = cell.seed if seed is None else int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.steps = 0
        # the item's design (None: parts are fastened where they are, as a bare simulator would)
        self.design: Design | None = None
        self.capture = Capture()
        self._build()

    # -- construction -----------------------------------------------------------------------------------------
    def _build(self) -> None:
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        # deterministic: fixed step, fixed solver iterations
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSolverIterations=50, deterministicOverlappingPairs=1,
                                    physicsClientId=c)
        sx, sy, th = (float(v) for v in self.cell.table_size)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[sx / 2, sy / 2, th / 2], physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[sx / 2, sy / 2, th / 2], rgbaColor=[0.82, 0.74, 0.62, 1],
                                  physicsClientId=c)
        self.table_uid = p.createMultiBody(0, col, vis, basePosition=[0, 0, -th / 2], physicsClientId=c)
        p.changeDynamics(self.table_uid, -1, lateralFriction=1.0, physicsClientId=c)
        self.floor_uid = p.loadURDF("plane.urdf", [0, 0, FLOOR_Z], physicsClientId=c)
        self.fixture_uids = self._build_fixtures()
        for name, arm in self.cell.arms.items():
            pos, quat = pose_to_pq(arm.base)
            uid = p.loadURDF(ARM_URDF, pos.tolist(), quat.tolist(), useFixedBase=True,
                             flags=p.URDF_USE_SELF_COLLISION, physicsClientId=c)
            by_name: dict[str, int] = {}
            links: dict[str, int] = {}
            for j in range(p.getNumJoints(uid, physicsClientId=c)):
                info = p.getJointInfo(uid, j, physicsClientId=c)
                by_name[info[1].decode()] = j
                links[info[12].decode()] = j
            for a, b in ALWAYS_TOUCHING:
                p.setCollisionFilterPair(uid, uid, links[a], links[b], 0, physicsClientId=c)
            self.arms[name] = _Arm(name, uid, [by_name[n] for n in ARM_JOINTS],
                                   [by_name[n] for n in GRIPPER_JOINTS], links)
        self._home_all()

    def _name_of(self, uid: int, link: int) -> str:
        """A readable name for a body and link of the world (for contact reports)."""
        if uid == self.table_uid:
            return "table"
        if uid == self.floor_uid:
            return "floor"
        if uid in self.fixture_uids:
            return f"fixture{self.fixture_uids.index(uid)}"
        for a in self.arms.values():
            if a.uid == uid:
                link_name = next((n for n, j in a.links.items() if j == link), "base")
                return f"{a.name}/{link_name}"
        part = next((x.id for x in self.parts.values() if x.uid == uid), None)
        return part or f"body{uid}"

    def arm_contacts(self, arm: str, min_force: float = 1.0) -> list[dict[str, Any]]:
        """What the arm (its links, and the part it holds) presses on now, strongest first: the world's account of
        why an arm stalled. Contacts between the held part and the gripper are left out (that is the grasp)."""
        a = self._arm(arm)
        c = self.client
        mine = [(a.uid, None)] + ([(self.parts[a.hold_part].uid, a.hold_part)] if a.hold_part in self.parts else [])
        out: dict[tuple[str, str], float] = {}
        for uid, held in mine:
            for cp in p.getContactPoints(bodyA=uid, physicsClientId=c):
                other, link_a, link_b, force = cp[2], cp[3], cp[4], float(cp[9])
                if other == a.uid or force < min_force:
                    continue  # the arm's own links, or the held part on its gripper
                key = (held or self._name_of(uid, link_a), self._name_of(other, link_b))
                out[key] = out.get(key, 0.0) + force
        return [{"link": k[0], "touches": k[1], "force_n": round(f, 1)}
                for k, f in sorted(out.items(), key=lambda kv: -kv[1])]

    def _build_fixtures(self) -> list[int]:
        """The board racks (static boxes from the config). Not parts: segmentation -1, like the table."""
        uids = []
        for T, ext in self.cell.fixture_boxes():
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=(np.asarray(ext) / 2).tolist(), physicsClientId=self.client)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=(np.asarray(ext) / 2).tolist(),
                                      rgbaColor=[0.45, 0.42, 0.40, 1], physicsClientId=self.client)
            pos, quat = pose_to_pq(T)
            uid = p.createMultiBody(0, col, vis, basePosition=pos.tolist(), baseOrientation=quat.tolist(),
                                    physicsClientId=self.client)
            p.changeDynamics(uid, -1, lateralFriction=0.8, physicsClientId=self.client)
            uids.append(uid)
        return uids

    def _home_all(self) -> None:
        for name, arm in self.cell.arms.items():
            self.set_joints(name, arm.home)
            self.set_gripper(name, 0.0, teleport=True)

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def __enter__(self) -> "CellWorld":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- arms -------------------------------------------------------------------------------------------------
    def _arm(self, arm: str) -> _Arm:
        try:
            return self.arms[arm]
        except KeyError:
            raise KeyError(f"unknown arm {arm!r}; known: {sorted(self.arms)}") from None

    def _check_q(self, q: Any) -> np.ndarray:
        q = np.asarray(q, float).reshape(-1)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError("need six finite joint positions")
        return q

    def set_joint_targets(self, arm: str, q: Any, dq: Any | None = None) -> None:
        """Position-control targets for the six joints (the sim driver streams these)."""
        a = self._arm(arm)
        q = np.clip(self._check_q(q), self.cell.limits.lower, self.cell.limits.upper)
        kw: dict[str, Any] = {}
        if dq is not None:
            kw["targetVelocities"] = np.asarray(dq, float).reshape(6).tolist()
        p.setJointMotorControlArray(a.uid, a.joints, p.POSITION_CONTROL, targetPositions=q.tolist(),
                                    forces=[200.0] * 6, positionGains=[0.3] * 6, velocityGains=[1.0] * 6,
                                    physicsClientId=self.client, **kw)

    def set_joints(self, arm: str, q: Any) -> None:
        """Teleport the six joints (zero velocity) and hold them there; positions outside the joint limits are
        refused (ValueError naming the joint): a teleport past a limit would leave the arm where no command reaches."""
        from m2s_ros.core.validate import check_joint_positions

        a = self._arm(arm)
        q = self._check_q(q)
        check_joint_positions(q, self.cell.limits.lower, self.cell.limits.upper, name=f"{arm} positions",
                              tolerance=1e-3)
        for j, v in zip(a.joints, q):
            p.resetJointState(a.uid, j, float(v), 0.0, physicsClientId=self.client)
        self.set_joint_targets(arm, q)
        self._move_held(a)

    def joint_states(self, arm: str) -> ArmState:
        a = self._arm(arm)
        st = p.getJointStates(a.uid, a.joints + a.gripper_joints[:1], physicsClientId=self.client)
        q = np.array([s[0] for s in st[:6]])
        dq = np.array([s[1] for s in st[:6]])
        tau = np.array([s[3] for s in st[:6]])
        g = float(st[6][0])
        closed = self.cell.limits.gripper_closed
        return ArmState(q, dq, tau, g, float(np.clip(g / closed, 0.0, 1.0)), a.hold_part)

    def set_gripper(self, arm: str, closed: bool | float, teleport: bool = False) -> None:
        """Close (True / 1.0) or open (False / 0.0) the gripper, or go to a fraction; all six joints are driven
        because PyBullet ignores the URDF's mimic joints."""
        a = self._arm(arm)
        frac = float(closed) if not isinstance(closed, bool) else (1.0 if closed else 0.0)
        if not np.isfinite(frac):
            raise ValueError("gripper fraction must be finite")
        frac = float(np.clip(frac, 0.0, 1.0))
        lim = self.cell.limits
        target = lim.gripper_open + frac * (lim.gripper_closed - lim.gripper_open)
        a.gripper_target = frac
        if teleport:
            for j in a.gripper_joints:
                p.resetJointState(a.uid, j, target, 0.0, physicsClientId=self.client)
        p.setJointMotorControlArray(a.uid, a.gripper_joints, p.POSITION_CONTROL, targetPositions=[target] * 6,
                                    forces=[20.0] * 6, physicsClientId=self.client)
        if frac < 0.5 and a.hold_part is not None:
            self._release(a)

    def tool_pose(self, arm: str) -> np.ndarray:
        """T_world_tool: the gripper base link moved `tool_offset` along its z axis."""
        a = self._arm(arm)
        ls = p.getLinkState(a.uid, a.links[GRIPPER_BASE_LINK], computeForwardKinematics=True,
                            physicsClientId=self.client)
        T = make_pose(ls[4], ls[5])
        return T @ make_pose([0, 0, self.cell.tool_offset])

    # -- parts ------------------------------------------------------------------------------------------------
    def spawn_part(
        self,
        id: str,
        mesh_path: str | Path,
        T_world_mesh: np.ndarray,
        mass: float | None = None,
        friction: float | None = None,
        static: bool = False,
        color: Any | None = None,
        index: int | None = None,
        collision: bool = True,
    ) -> int:
        """Add a part; returns its index (its value in the segmentation image). `index` and `collision=False`
        serve the render mirror (same indices, visual only)."""
        if id in self.parts:
            raise ValueError(f"part {id!r} already exists")
        mesh_path = Path(mesh_path)
        if not mesh_path.exists():
            raise FileNotFoundError(f"mesh {mesh_path} not found")
        T_world_mesh = np.asarray(T_world_mesh, float)
        if T_world_mesh.shape != (4, 4) or not np.all(np.isfinite(T_world_mesh)):
            raise ValueError("T_world_mesh must be a finite 4x4 matrix")
        from m2s_ros.core.validate import Workspace

        # a part far outside the cell (1e300 m) would poison the broadphase of every later step
        Workspace.from_config(self.cell.raw, self.cell.table_size).check_point(T_world_mesh[:3, 3], f"part {id!r}")
        mass = self.cell.part_mass if mass is None else float(mass)
        friction = self.cell.part_friction if friction is None else float(friction)
        mesh = load_mesh(mesh_path)
        com = np.asarray(mesh.center_mass if mesh.is_volume else mesh.bounds.mean(axis=0), float)
        index = self._next_index if index is None else int(index)
        self._next_index = max(self._next_index, index + 1)
        rgba = list(color) if color is not None else [*_PALETTE[index % len(_PALETTE)], 1.0]
        c = self.client
        col = -1
        if collision:
            col = p.createCollisionShape(p.GEOM_MESH, fileName=str(collision_mesh(mesh_path, self.cache_dir)),
                                         collisionFramePosition=(-com).tolist(), physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(mesh_path), rgbaColor=rgba,
                                  visualFramePosition=(-com).tolist(), physicsClientId=c)
        T_mesh_com = make_pose(com)
        pos, quat = pose_to_pq(T_world_mesh @ T_mesh_com)
        uid = p.createMultiBody(0.0 if static else mass, col, vis, basePosition=pos.tolist(),
                                baseOrientation=quat.tolist(), physicsClientId=c)
        p.changeDynamics(uid, -1, lateralFriction=friction, spinningFriction=0.001, rollingFriction=0.0005,
                         physicsClientId=c)
        self.parts[id] = _Part(id, index, uid, str(mesh_path), T_mesh_com, static, extra={"rgba": rgba})
        self._uid_to_index[uid] = index
        self.parts_version += 1
        return index

    def _part(self, id: str) -> _Part:
        try:
            return self.parts[id]
        except KeyError:
            raise KeyError(f"unknown part {id!r}") from None

    def part_pose(self, id: str) -> np.ndarray:
        """T_world_mesh of a part now."""
        part = self._part(id)
        pos, quat = p.getBasePositionAndOrientation(part.uid, physicsClientId=self.client)
        return make_pose(pos, quat) @ invert(part.T_mesh_com)

    def set_part_pose(self, id: str, T_world_mesh: np.ndarray) -> None:
        part = self._part(id)
        pos, quat = pose_to_pq(np.asarray(T_world_mesh, float) @ part.T_mesh_com)
        p.resetBasePositionAndOrientation(part.uid, pos.tolist(), quat.tolist(), physicsClientId=self.client)
        p.resetBaseVelocity(part.uid, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def part_poses(self) -> dict[str, np.ndarray]:
        return {pid: self.part_pose(pid) for pid in self.parts}

    def part_index(self, id: str) -> int:
        return self._part(id).index

    def remove_part(self, id: str) -> None:
        part = self._part(id)
        for a in self.arms.values():
            if a.hold_part == id:
                self._release(a)
        for other in self.parts.values():
            if id in other.joints:
                self.unfasten(other.id, id)
        for to in list(part.joints):
            self.unfasten(id, to)
        p.removeBody(part.uid, physicsClientId=self.client)
        self._uid_to_index.pop(part.uid, None)
        del self.parts[id]
        self.parts_version += 1

    def clear(self) -> None:
        """Remove every part (arms and table stay)."""
        for pid in list(self.parts):
            self.remove_part(pid)
        self._uid_to_index.clear()
        self._next_index = 0

    def _com_pose(self, uid: int, link: int = -1) -> np.ndarray:
        if link < 0:
            pos, quat = p.getBasePositionAndOrientation(uid, physicsClientId=self.client)
        else:
            pos, quat = p.getLinkState(uid, link, computeForwardKinematics=True, physicsClientId=self.client)[:2]
        return make_pose(pos, quat)

    def _fixed(self, parent: int, parent_link: int, child: int, T_child_com: np.ndarray | None = None) -> int:
        """Fixed constraint holding `child` where it is now (or at `T_child_com`) relative to (parent, link);
        parent -1 = world."""
        T_child = self._com_pose(child) if T_child_com is None else T_child_com
        if parent < 0:  # PyBullet's form for "body to world": the body is the parent, the world the child
            pos, quat = pose_to_pq(T_child)
            cid = p.createConstraint(child, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos.tolist(),
                                     [0, 0, 0, 1], quat.tolist(), physicsClientId=self.client)
        else:
            pos, quat = pose_to_pq(invert(self._com_pose(parent, parent_link)) @ T_child)
            cid = p.createConstraint(parent, parent_link, child, -1, p.JOINT_FIXED, [0, 0, 0], pos.tolist(),
                                     [0, 0, 0], quat.tolist(), [0, 0, 0, 1], physicsClientId=self.client)
        p.changeConstraint(cid, maxForce=2000.0, physicsClientId=self.client)
        return cid

    def fastened_group(self, part: str) -> set[str]:
        """The parts joined to `part` through fastenings, itself included (one rigid body in effect)."""
        group, todo = {part}, [part]
        while todo:
            x = todo.pop()
            for other in self.parts.values():
                linked = x in other.joints or other.id in self.parts[x].joints
                if linked and other.id not in group:
                    group.add(other.id)
                    todo.append(other.id)
        return group

    def _collide_groups(self, a: set[str], b: set[str], enable: bool) -> None:
        for x in a:
            for y in b:
                p.setCollisionFilterPair(self.parts[x].uid, self.parts[y].uid, -1, -1, int(enable),
                                         physicsClientId=self.client)

    def set_design(self, design: Design | None, capture: Capture | None = None) -> None:
        """The item's design (None: no judgement) and the capture range of an insertion."""
        self.design = design
        self.capture = capture or Capture()

    def fasten(self, part: str, to: str) -> Judgement | None:
        """Join `part` to part `to` (or to "world"/"table": a clamp, never judged) by a fixed constraint. A part may
        be fastened to several others; joining two parts already joined (directly or through others) is refused.

        With a design set, the world judges the insertion: the part's fastened group must lie within the capture
        range of a design-consistent pose relative to `to`'s group (identical parts may trade places on either side,
        any symmetric variant fills a slot). It is then moved to exactly that pose (a chamfered dowel pulls a part
        that is close into its seat) and fastened there, and the judgement is returned; otherwise `OffTarget` is
        raised and nothing changes. Without a design the part is fastened where it is (returns None)."""
        pa = self._part(part)
        judgement = None
        if to in ("world", "table"):
            to = "world"
            if to in pa.joints:
                raise ValueError(f"part {part!r} is already fastened to the world")
            parent = -1
        else:
            if to == part:
                raise ValueError("cannot fasten a part to itself")
            parent = self._part(to).uid
            if part in self.fastened_group(to):
                raise ValueError(f"{part!r} and {to!r} are already joined")
            if self.design is not None:
                moving, fixed = self.fastened_group(part), self.fastened_group(to)
                judgement = self.design.judge_fastening(part, to, {m: self.part_pose(m) for m in moving},
                                                        {m: self.part_pose(m) for m in fixed}, self.capture)
                if not judgement.ok:
                    raise OffTarget(judgement)
                self._snap(moving, judgement.poses[part] @ invert(self.part_pose(part)))
            # parts joined rigidly touch or overlap a little: contacts inside a subassembly would fight the joint
            self._collide_groups(self.fastened_group(part), self.fastened_group(to), False)
        pa.joints[to] = self._fixed(parent, -1, pa.uid)
        return judgement

    def _snap(self, group: set[str], delta: np.ndarray) -> None:
        """Move a fastened group rigidly by `delta` (world frame); a gripper holding one of its parts keeps holding
        it where it now is, and a clamp to the world moves along, so no constraint pulls it back."""
        for pid in group:
            self.set_part_pose(pid, delta @ self.part_pose(pid))
        for a in self.arms.values():
            if a.hold_part in group and a.hold_cid is not None:
                p.removeConstraint(a.hold_cid, physicsClientId=self.client)
                a.hold_cid = self._fixed(a.uid, a.links[GRIPPER_BASE_LINK], self.parts[a.hold_part].uid)
        for pid in group:
            if "world" in self.parts[pid].joints:
                pos, quat = pose_to_pq(self._com_pose(self.parts[pid].uid))
                p.changeConstraint(self.parts[pid].joints["world"], jointChildPivot=pos.tolist(),
                                   jointChildFrameOrientation=quat.tolist(), maxForce=2000.0,
                                   physicsClientId=self.client)

    def unfasten(self, part: str, to: str | None = None) -> None:
        """Undo `fasten(part, to)`; without `to`, every fastening made with `part` as the first argument."""
        pa = self._part(part)
        if not pa.joints:
            raise ValueError(f"part {part!r} is not fastened")
        if to in ("world", "table"):
            to = "world"
        targets = list(pa.joints) if to is None else [to]
        for t in targets:
            if t not in pa.joints:
                raise ValueError(f"part {part!r} is not fastened to {t!r}")
            p.removeConstraint(pa.joints.pop(t), physicsClientId=self.client)
            if t in self.parts:
                self._collide_groups(self.fastened_group(part), self.fastened_group(t), True)

    # -- grasp assist (simulation aid) -------------------------------------------------------------------------
    def _between_fingers(self, a: _Arm, margin: float = 0.004) -> str | None:
        for part in self.parts.values():
            if part.static:
                continue
            near = [
                p.getClosestPoints(a.uid, part.uid, margin, linkIndexA=a.links[f], physicsClientId=self.client)
                for f in FINGER_LINKS
            ]
            if all(near):
                return part.id
        return None

    def _grasp(self, a: _Arm, part_id: str) -> None:
        part = self.parts[part_id]
        a.hold_cid = self._fixed(a.uid, a.links[GRIPPER_BASE_LINK], part.uid)
        a.hold_part = part_id
        # fingers stop where they met the part (as a real gripper would), not close through it
        g = p.getJointState(a.uid, a.gripper_joints[0], physicsClientId=self.client)[0]
        p.setJointMotorControlArray(a.uid, a.gripper_joints, p.POSITION_CONTROL, targetPositions=[g] * 6,
                                    forces=[20.0] * 6, physicsClientId=self.client)
        # the constraint holds the part; finger contacts would only fight it
        for link in a.links.values():
            p.setCollisionFilterPair(a.uid, part.uid, link, -1, 0, physicsClientId=self.client)
        log.debug("%s grasps %s (sim grasp assist)", a.name, part_id)

    def _release(self, a: _Arm) -> None:
        if a.hold_cid is not None:
            p.removeConstraint(a.hold_cid, physicsClientId=self.client)
        if a.hold_part in self.parts:
            uid = self.parts[a.hold_part].uid
            for link in a.links.values():
                p.setCollisionFilterPair(a.uid, uid, link, -1, 1, physicsClientId=self.client)
        a.hold_cid, a.hold_part = None, None

    def _move_held(self, a: _Arm) -> None:
        """After a teleport, bring a held part along (constraints only act while stepping)."""
        if a.hold_part is None:
            return
        info = p.getConstraintInfo(a.hold_cid, physicsClientId=self.client)
        T_rel = make_pose(info[6], info[8])
        T = self._com_pose(a.uid, a.links[GRIPPER_BASE_LINK]) @ T_rel
        pos, quat = pose_to_pq(T)
        p.resetBasePositionAndOrientation(self.parts[a.hold_part].uid, pos.tolist(), quat.tolist(),
                                          physicsClientId=self.client)

    def held_part(self, arm: str) -> str | None:
        return self._arm(arm).hold_part

    # -- stepping ---------------------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        for _ in range(int(n)):
            p.stepSimulation(physicsClientId=self.client)
            self.steps += 1
            if self.grasp_assist and self.steps % 4 == 0:
                for a in self.arms.values():
                    if a.hold_part is None and a.gripper_target >= 0.5:
                        pid = self._between_fingers(a)
                        if pid is not None:
                            self._grasp(a, pid)

    @property
    def sim_time(self) -> float:
        return self.steps * self.dt

    def reset(self, seed: int | None = None) -> None:
        """Back to the initial world: no parts, arms at home, grippers open, the random stream reseeded."""
        for a in self.arms.values():
            self._release(a)
        self.clear()
        self.seed = self.cell.seed if seed is None else int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.steps = 0
        self._build()

    # -- camera -----------------------------------------------------------------------------------------------
    def view_matrix(self) -> list[float]:
        """OpenGL view matrix (column-major) of the scene camera (`core.camera`)."""
        return gl_matrices(self.cell.camera)[0]

    def projection_matrix(self) -> list[float]:
        """OpenGL projection (column-major) equivalent to the pinhole K with the config's near/far planes, with
        TinyRenderer's row correction (`core.camera`: the camera perception is measured on)."""
        return gl_matrices(self.cell.camera)[1]

    def render_camera(self, noise: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(rgb uint8 HxWx3, depth float32 metres along the optical axis (0 = no return), seg int32 part index or
        -1, K 3x3) from the scene camera. `noise` (default: config `depth_noise`) adds D435-like depth noise."""
        cam = self.cell.camera
        rgb, depth, seg_uid = render_rgbd(self.client, cam)
        if cam.depth_noise if noise is None else noise:
            depth = self.add_depth_noise(depth)
        out = np.full(depth.shape, -1, np.int32)
        for uid, idx in self._uid_to_index.items():
            out[seg_uid == uid] = idx
        return rgb, depth, out, cam.K.copy()

    def add_depth_noise(self, depth: np.ndarray) -> np.ndarray:
        """The D435 depth noise model perception is measured with (`perception.depth_noise.apply_depth_noise`:
        disparity noise and quantisation, holes at depth edges, dropout), drawn from the world's seeded stream;
        pixels with no return stay 0."""
        return apply_depth_noise(depth, self.cell.camera.K, self.rng)

    # -- mirror for rendering in another process ---------------------------------------------------------------
    def scene_state(self, with_parts: bool = True) -> dict[str, Any]:
        """What a visual mirror needs to draw the same picture: every arm joint and every part pose."""
        c = self.client
        arms = {name: [s[0] for s in p.getJointStates(a.uid, list(range(p.getNumJoints(a.uid, physicsClientId=c))),
                                                       physicsClientId=c)]
                for name, a in self.arms.items()}
        poses = {pid: self.part_pose(pid) for pid in self.parts}
        state: dict[str, Any] = {"arms": arms, "poses": poses, "parts_version": self.parts_version}
        if with_parts:
            state["parts"] = [(pt.id, pt.mesh, pt.index, pt.extra.get("rgba")) for pt in self.parts.values()]
        return state

    def apply_scene_state(self, state: dict[str, Any]) -> None:
        """Make this (mirror) world look like the state: parts rebuilt when given, joints and poses set."""
        c = self.client
        if "parts" in state:
            self.clear()
            for pid, mesh, index, rgba in state["parts"]:
                self.spawn_part(pid, mesh, state["poses"][pid], static=True, color=rgba, index=index, collision=False)
        for name, qs in state["arms"].items():
            a = self.arms[name]
            for j, q in enumerate(qs):
                p.resetJointState(a.uid, j, q, 0.0, physicsClientId=c)
        for pid, T in state["poses"].items():
            if pid in self.parts:
                self.set_part_pose(pid, T)

    def snapshot_png(self, path: str | Path) -> Path:
        """Write the scene camera's colour image as a PNG."""
        import cv2

        rgb, _, _, _ = self.render_camera(noise=False)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        return path
