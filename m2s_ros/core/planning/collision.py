"""Collision checking for one arm in the cell: pinocchio + coal, and a pybullet checker with the same interface.

What one check covers (`CollisionChecker.in_collision(q)`):
- the arm's links and gripper (convex pieces: one hull per object of the URDF's V-HACD .obj files, one per STL,
  as pybullet builds them) against the table, the scene bodies (parts and fastened subassemblies, as convex hulls
  of their meshes or as an octree of a point cloud) and the other arm (at its current configuration, or at samples
  of its planned motion: a conservative swept volume);
- self-collision, with the exclusions of `self_collision_exclusions` (adjacent links, the gripper's linkage whose
  pairs always touch, pairs in contact on nearly every random configuration);
- the held part, attached to the tool, against all of the above except the gripper holding it; pairs named in
  `allowed` (e.g. the held part and its mating parts during an insertion) are not checked.
"""
from __future__ import annotations

import functools
import logging
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np
import pinocchio as pin
import coal

from m2s_ros.core.geometry import transform_points
from m2s_ros.core.planning.kinematics import GRIPPER_BASE, ArmKinematics

log = logging.getLogger(__name__)

GRIPPER_LINKS = {
    GRIPPER_BASE, "left_outer_knuckle", "left_finger", "left_inner_knuckle",
    "right_outer_knuckle", "right_finger", "right_inner_knuckle",
}
TABLE_ID = "table"


# -- geometry ------------------------------------------------------------------------------------------------------
def _vec3s(points: np.ndarray) -> coal.StdVec_Vec3s:
    v = coal.StdVec_Vec3s()
    for p in np.asarray(points, float):
        v.append(p)
    return v


_HULLS: dict[bytes, coal.ConvexBase] = {}


def convex_from_points(points: np.ndarray) -> coal.ConvexBase:
    """coal convex hull of a point set (qhull), the shape pybullet builds from a mesh's vertices (cached: geometry
    is shared read-only between checkers, only placements differ)."""
    pts = np.ascontiguousarray(np.asarray(points, float))
    key = pts.tobytes()
    hull = _HULLS.get(key)
    if hull is None:
        if len(_HULLS) > 4096:
            _HULLS.clear()
        hull = coal.Convex.convexHull(_vec3s(np.unique(np.round(pts, 9), axis=0)), False, "")
        _HULLS[key] = hull
    return hull


@functools.lru_cache(maxsize=64)
def mesh_pieces(path: str, scale: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> tuple[np.ndarray, ...]:
    """Convex pieces (vertex arrays) of a collision mesh file."""
    from m2s_ros.core.mesh import load_mesh, obj_objects

    p = Path(path)
    if p.suffix.lower() == ".obj":
        pieces = obj_objects(p)  # V-HACD output: one convex piece per `o` object
    else:
        pieces = [np.asarray(load_mesh(p).vertices)]
    return tuple(np.asarray(v, float) * np.asarray(scale) for v in pieces)


@dataclass
class Body:
    """An obstacle or a part: meshes (files or vertex arrays) or a point cloud, in its own frame, at T_world_body.

    For a part the body frame is its mesh frame (the assembled item's frame). `points` is a point cloud in the body
    frame (perception); it becomes an octree of `octree_resolution`.
    """

    id: str
    T_world_body: np.ndarray
    meshes: list = field(default_factory=list)  # paths, trimesh.Trimesh or (N, 3) vertex arrays
    points: np.ndarray | None = None
    octree_resolution: float = 0.01
    box: np.ndarray | None = None  # full extents of a box centred at the body frame (the table)

    def vertex_sets(self) -> list[np.ndarray]:
        """Vertex arrays of the meshes in the body frame (one convex hull each)."""
        out = []
        for m in self.meshes:
            if isinstance(m, (str, Path)):
                out.extend(mesh_pieces(str(m)))
            elif hasattr(m, "vertices"):
                out.append(np.asarray(m.vertices, float))
            else:
                out.append(np.asarray(m, float))
        return out

    def all_points(self) -> np.ndarray:
        """Every vertex (or cloud point) in the body frame."""
        if self.points is not None:
            return np.asarray(self.points, float)
        if self.box is not None:
            h = np.asarray(self.box) / 2
            return np.array([[sx * h[0], sy * h[1], sz * h[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return np.vstack(self.vertex_sets())

    def coal_geometries(self) -> list[coal.CollisionGeometry]:
        if self.box is not None:
            return [coal.Box(*[float(x) for x in self.box])]
        if self.points is not None:
            return [coal.makeOctree(np.asarray(self.points, float), float(self.octree_resolution))]
        return [convex_from_points(v) for v in self.vertex_sets()]


def table_body(table_size: Sequence[float]) -> Body:
    """The table as a box whose top face is z = 0."""
    sx, sy, th = (float(v) for v in table_size)
    T = np.eye(4)
    T[2, 3] = -th / 2
    return Body(TABLE_ID, T, box=np.array([sx, sy, th]))


@dataclass
class HeldPart:
    """A part attached to the tool: T_tool_body stays fixed while it is carried."""

    body: Body
    T_tool_body: np.ndarray


@dataclass
class OtherArm:
    """The other arm as an obstacle: one configuration (its state) or several (samples of its planned motion)."""

    kin: ArmKinematics
    configurations: list[np.ndarray]
    gripper: float = 0.0
    held: HeldPart | None = None


@dataclass
class CollisionScene:
    """Everything a checker needs besides the arm's own configuration."""

    bodies: list[Body] = field(default_factory=list)  # table, parts, fastened subassemblies (static)
    held: HeldPart | None = None
    gripper: float = 0.0  # drive joint value of this arm's gripper
    other_arms: list[OtherArm] = field(default_factory=list)
    allowed: set[frozenset[str]] = field(default_factory=set)  # pairs of ids (held part id, body id, "gripper")

    def allows(self, a: str, b: str) -> bool:
        return frozenset((a, b)) in self.allowed


class CollisionChecker(Protocol):
    name: str
    n_checks: int

    def in_collision(self, q: np.ndarray) -> bool: ...

    def colliding_pairs(self, q: np.ndarray) -> list[tuple[str, str]]: ...


# -- robot link geometry --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkPiece:
    link: str
    parent_joint: int
    parent_frame: int
    placement: np.ndarray  # joint frame -> piece
    vertices: np.ndarray


@functools.lru_cache(maxsize=4)
def _robot_pieces_cached(urdf: str) -> tuple[LinkPiece, ...]:
    model = pin.buildModelFromUrdf(urdf)
    pkg = str(Path(urdf).parent)
    gm = pin.buildGeomFromUrdf(model, urdf, pin.GeometryType.COLLISION, package_dirs=[pkg])
    pieces = []
    for go in gm.geometryObjects:
        link = re.sub(r"_\d+$", "", go.name)
        scale = tuple(float(s) for s in np.asarray(go.meshScale).ravel()) if go.meshPath else (1.0, 1.0, 1.0)
        for verts in mesh_pieces(go.meshPath, scale):
            pieces.append(LinkPiece(link, go.parentJoint, go.parentFrame, go.placement.homogeneous.copy(), verts))
    return tuple(pieces)


def robot_pieces(kin: ArmKinematics) -> list[LinkPiece]:
    """Convex collision pieces of every link (geometry in the link frame; placement relative to its joint)."""
    out = []
    for p in _robot_pieces_cached(str(kin.urdf)):
        placement = p.placement
        if p.parent_joint == 0:  # fixed to the world: fold the arm's base transform in
            placement = kin.T_world_base @ placement
        out.append(LinkPiece(p.link, p.parent_joint, p.parent_frame, placement, p.vertices))
    return out


_ADJACENT = [
    ("link_base", "link1"), ("link1", "link2"), ("link2", "link3"), ("link3", "link4"), ("link4", "link5"),
    ("link5", "link6"),
]


_EXCLUSIONS: dict[tuple[str, int, int], frozenset[frozenset[str]]] = {}


def self_collision_exclusions(kin: ArmKinematics, n_samples: int = 200, seed: int = 0) -> frozenset[frozenset[str]]:
    """Link pairs not checked for self-collision: adjacent links, the gripper with itself and link6 (bolted together;
    four linkage pairs always touch), and pairs in contact on >= 95 % of random configurations (structural
    contacts). The same for every arm of one URDF (the base transform does not matter), so computed once."""
    key = (str(kin.urdf), n_samples, seed)
    if key in _EXCLUSIONS:
        return _EXCLUSIONS[key]
    excl = {frozenset(p) for p in _ADJACENT}
    grip = GRIPPER_LINKS | {"link6"}
    excl |= {frozenset((a, b)) for a in grip for b in grip if a != b}
    checker = CoalChecker(kin, CollisionScene(), self_exclusions=frozenset(excl))
    counts: dict[frozenset[str], int] = {}
    rng = np.random.default_rng(seed)
    for _ in range(n_samples):
        q = rng.uniform(kin.lower, kin.upper)
        for a, b in checker.colliding_pairs(q):
            counts[frozenset((a, b))] = counts.get(frozenset((a, b)), 0) + 1
    excl |= {pair for pair, c in counts.items() if c >= 0.95 * n_samples}
    _EXCLUSIONS[key] = frozenset(excl)
    return _EXCLUSIONS[key]


# -- the other arm's motion as an obstacle -------------------------------------------------------------------------
SWEEP_STEP_RAD = 0.02  # joint-space spacing the other arm's motion is sampled at before it is swept
SWEEP_CHUNK_M = 0.08  # a swept hull spans at most this much of a point's travel: close to the true sweep
ARM_LINKS = ("link_base", "link1", "link2", "link3", "link4", "link5", "link6")


def swept_hulls(vertex_paths: np.ndarray, chunk: float = SWEEP_CHUNK_M) -> list[np.ndarray]:
    """Point sets whose convex hulls cover a rigid piece's motion: `vertex_paths` (K, N, 3) holds its N hull vertices
    at K configurations in order; consecutive configurations are grouped while no vertex travels more than `chunk`
    from the group's first, and neighbouring groups share a configuration, so the hulls leave no gap."""
    K = len(vertex_paths)
    out: list[np.ndarray] = []
    start = 0
    while True:
        end = start + 1
        while end < K and np.max(np.linalg.norm(vertex_paths[end] - vertex_paths[start], axis=1)) <= chunk:
            end += 1
        # [start, end) moved at most `chunk`; include `end` itself to bridge to the next group
        stop = min(end, K - 1)
        out.append(vertex_paths[start:stop + 1].reshape(-1, 3))
        if stop >= K - 1:
            return out
        start = stop


@functools.lru_cache(maxsize=8)
def _link_hull_vertices(kin: ArmKinematics) -> tuple[tuple[str, int, np.ndarray], ...]:
    """(link, parent joint, hull vertices in the joint frame) per link: its V-HACD pieces merged into one hull."""
    from scipy.spatial import ConvexHull

    by_link: dict[str, list] = {}
    for p in robot_pieces(kin):
        by_link.setdefault(p.link, []).append(p)
    hand = [ps for link, ps in by_link.items() if link not in ARM_LINKS]
    out = []
    for link, ps in [(k, v) for k, v in by_link.items() if k in ARM_LINKS]:
        pts = np.vstack([transform_points(x.placement, x.vertices) for x in ps])
        out.append((link, ps[0].parent_joint, _kdop_vertices(pts[ConvexHull(pts).vertices])))
    if hand:  # the gripper's links as one piece on joint6, covering its fingers open and closed
        j6 = kin.model.getJointId("joint6")
        sets = []
        for grip in (kin.limits.gripper_open, kin.limits.gripper_closed):
            pin.forwardKinematics(kin.model, kin.data, kin.full_q(np.zeros(len(kin.lower)), grip))
            T6inv = np.linalg.inv(kin.data.oMi[j6].homogeneous)
            sets += [transform_points(T6inv @ kin.data.oMi[x.parent_joint].homogeneous @ x.placement, x.vertices)
                     for ps in hand for x in ps]
        pts = np.vstack(sets)
        out.append(("hand", j6, _kdop_vertices(pts[ConvexHull(pts).vertices])))
    return tuple(out)


def _kdop_vertices(pts: np.ndarray) -> np.ndarray:
    """Corners of the 26-DOP around `pts`: a convex polytope that contains them with a few dozen corners, where a
    link's own hull has hundreds (sweeping those costs ~10 ms a hull)."""
    from scipy.spatial import HalfspaceIntersection

    axes = np.array([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)],
                    float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    offsets = (pts @ axes.T).max(axis=0)
    hs = HalfspaceIntersection(np.hstack([axes, -offsets[:, None]]), pts.mean(axis=0))
    return np.unique(np.round(hs.intersections, 9), axis=0)


def other_arm_sweep(oa: OtherArm) -> list[tuple[str, str, np.ndarray]]:
    """(name, owner tag, world points) whose convex hulls cover the other arm (and what it holds) over its
    configurations, densified to `SWEEP_STEP_RAD` first, so a motion given by its corners is covered between them."""
    from m2s_ros.core.planning.rrt import densify

    qs = np.asarray(oa.configurations, float).reshape(-1, len(oa.kin.lower))
    if len(qs) > 1:
        qs = densify(qs, SWEEP_STEP_RAD)
    links = _link_hull_vertices(oa.kin)
    paths: dict[str, list[np.ndarray]] = {link: [] for link, _, _ in links}
    held_sets = []
    if oa.held is not None:
        b = oa.held.body
        held_sets = [np.asarray(b.points, float)] if b.points is not None else b.vertex_sets()
        held_sets = [_kdop_vertices(vs) for vs in held_sets if len(vs) > 3]
    held_paths: list[list[np.ndarray]] = [[] for _ in held_sets]
    for q in qs:
        pin.forwardKinematics(oa.kin.model, oa.kin.data, oa.kin.full_q(q, oa.gripper))
        for link, joint, verts in links:
            paths[link].append(transform_points(oa.kin.data.oMi[joint].homogeneous, verts))
        if held_sets:
            T = oa.kin.fk(q) @ oa.held.T_tool_body
            for acc, vs in zip(held_paths, held_sets):
                acc.append(transform_points(T, vs))
    out = [(f"other_{link}", link, pts) for link, _, _ in links for pts in swept_hulls(np.asarray(paths[link]))]
    out += [("other_held", "held", pts) for acc in held_paths for pts in swept_hulls(np.asarray(acc))]
    # a 26-DOP of each swept set: a few dozen corners (a link's sweep has hundreds of hull vertices, and coal's hull
    # of them costs ~10 ms each)
    return [(n, o, _kdop_vertices(pts)) for n, o, pts in out]


# -- the coal checker -----------------------------------------------------------------------------------------------
class CoalChecker:
    """Pinocchio + coal collision check of one arm; built once per scene, then `in_collision(q)` per configuration.

    All geometry lives in one pinocchio GeometryModel (arm pieces on their joints, the held part on joint6, everything
    else on the universe joint), and a dynamic AABB tree broad phase picks the candidate pairs, so one check is a
    single C++ call.
    """

    name = "coal"

    def __init__(
        self,
        kin: ArmKinematics,
        scene: CollisionScene,
        *,
        self_exclusions: frozenset[frozenset[str]] | None = None,
        padding: float = 0.0,
    ) -> None:
        self.kin = kin
        self.scene = scene
        self.n_checks = 0
        self.check_time = 0.0
        self.model = kin.model
        self.data = self.model.createData()
        excl = self_exclusions if self_exclusions is not None else self_collision_exclusions(kin)
        gm = pin.GeometryModel()
        self.owner: list[str] = []  # per geometry: "arm:<link>", "held:<id>", "body:<id>", "other:<link>"
        universe = 0
        frame0 = 0

        def add(name: str, owner: str, joint: int, frame: int, placement: np.ndarray, geom) -> int:
            go = pin.GeometryObject(f"{name}_{gm.ngeoms}", joint, frame, pin.SE3(placement), geom)
            self.owner.append(owner)
            return gm.addGeometryObject(go)

        for p in robot_pieces(kin):
            add(p.link, f"arm:{p.link}", p.parent_joint, p.parent_frame, p.placement, convex_from_points(p.vertices))
        j6 = self.model.getJointId("joint6")
        tool = self.model.frames[kin.tool_frame]
        if scene.held is not None:
            T_j6_body = tool.placement.homogeneous @ scene.held.T_tool_body
            for g in scene.held.body.coal_geometries():
                add(f"held_{scene.held.body.id}", f"held:{scene.held.body.id}", j6, kin.tool_frame, T_j6_body, g)
        for b in scene.bodies:
            for g in b.coal_geometries():
                add(f"body_{b.id}", f"body:{b.id}", universe, frame0, b.T_world_body, g)
        for oa in scene.other_arms:
            # The other arm is a static obstacle here: its motion as swept hulls (`swept_hulls`), each link's V-HACD
            # pieces merged into one hull, so a long motion adds a few geometries, not one set per trajectory sample.
            for name, owner_tag, verts in other_arm_sweep(oa):
                add(name, f"other:{oa.kin.name}", universe, frame0, np.eye(4), convex_from_points(verts))
        # Collision pairs: only the moving geometry (arm, held part) against the rest and against each other.
        held_id = scene.held.body.id if scene.held is not None else None
        memo: dict[tuple[str, str], bool] = {}
        n_moving = sum(1 for o in self.owner if o.startswith(("arm:", "held:")))  # added first
        for i in range(n_moving):
            oi = self.owner[i]
            for j in range(i + 1, gm.ngeoms):
                key = (oi, self.owner[j])
                act = memo.get(key)
                if act is None:
                    act = memo[key] = self._pair_active(oi, self.owner[j], excl, held_id)
                if act:
                    gm.addCollisionPair(pin.CollisionPair(i, j))
        self.gmodel = gm
        self.gdata = gm.createData()
        if padding > 0:
            # clearance from parts and the other arm only: links of one arm, and the lower links and the table,
            # are close by design
            for k, cp in enumerate(gm.collisionPairs):
                if self._padded(self.owner[cp.first], self.owner[cp.second]):
                    self.gdata.collisionRequests[k].security_margin = padding
        self.manager = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(self.model, self.gmodel, self.gdata)

    @staticmethod
    def _padded(a: str, b: str) -> bool:
        kinds = {a.split(":", 1)[0], b.split(":", 1)[0]}
        if not kinds & {"arm", "held"}:
            return False
        return "other" in kinds or ("body" in kinds and f"body:{TABLE_ID}" not in (a, b))

    def _pair_active(self, a: str, b: str, excl: frozenset[frozenset[str]], held_id: str | None) -> bool:
        ka, na = a.split(":", 1)
        kb, nb = b.split(":", 1)
        moving = ("arm", "held")
        if ka not in moving and kb not in moving:
            return False  # static against static
        if ka == "arm" and kb == "arm":
            return na != nb and frozenset((na, nb)) not in excl
        if ka == "held" and kb == "held":
            return False
        if {ka, kb} == {"arm", "held"}:
            link = na if ka == "arm" else nb
            # The gripper holds the part; the wrist is right behind it.
            return link not in GRIPPER_LINKS and link != "link6"
        mk, mn, sk, sn = (ka, na, kb, nb) if ka in moving else (kb, nb, ka, na)
        if mn == "link_base" and sn == TABLE_ID:
            return False  # the arm is bolted to the table
        if sk == "body":
            if mk == "held" and self.scene.allows(mn, sn):
                return False
            if mk == "arm" and (self.scene.allows("arm", sn) or (mn in GRIPPER_LINKS and self.scene.allows("gripper", sn))):
                return False
        return True

    def in_collision(self, q: np.ndarray) -> bool:
        """True when any active pair touches at the arm configuration q."""
        t = time.perf_counter()
        self.n_checks += 1
        hit = pin.computeCollisions(self.model, self.data, self.manager, self.kin.full_q(q, self.scene.gripper), True)
        self.check_time += time.perf_counter() - t
        return bool(hit)

    def colliding_pairs(self, q: np.ndarray) -> list[tuple[str, str]]:
        """Every active pair in contact at q, by owner (for diagnostics and tests)."""
        pin.updateGeometryPlacements(self.model, self.data, self.gmodel, self.gdata, self.kin.full_q(q, self.scene.gripper))
        out = set()
        for k, cp in enumerate(self.gmodel.collisionPairs):
            if pin.computeCollision(self.gmodel, self.gdata, k):
                a, b = self.owner[cp.first].split(":", 1)[1], self.owner[cp.second].split(":", 1)[1]
                out.add(tuple(sorted((a, b))))
        return sorted(out)

    def min_distance(self, q: np.ndarray, owners_prefix: str = "body:") -> float:
        """Smallest distance between the arm (or held part) and bodies whose owner starts with `owners_prefix`."""
        pin.updateGeometryPlacements(self.model, self.data, self.gmodel, self.gdata, self.kin.full_q(q, self.scene.gripper))
        best = np.inf
        for k, cp in enumerate(self.gmodel.collisionPairs):
            oa, ob = self.owner[cp.first], self.owner[cp.second]
            if oa.startswith(owners_prefix) or ob.startswith(owners_prefix):
                best = min(best, pin.computeDistance(self.gmodel, self.gdata, k).min_distance)
        return float(best)


# -- the pybullet checker -------------------------------------------------------------------------------------------
class _PybulletWorld:
    """One pybullet client per process, reused by every PybulletChecker: loading the URDFs is the slow part, so the
    arms stay loaded (a pool per arm, parked far away when unused) and only the static bodies are rebuilt when a
    different checker becomes active."""

    _instance: "_PybulletWorld | None" = None

    def __init__(self) -> None:
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)
        self.pool: dict[str, list[int]] = {}
        self.active: "PybulletChecker | None" = None
        self.bodies: list[int] = []

    @classmethod
    def get(cls) -> "_PybulletWorld":
        if cls._instance is None:
            cls._instance = _PybulletWorld()
        return cls._instance

    def robots(self, kin: ArmKinematics, n: int) -> list[int]:
        from scipy.spatial.transform import Rotation

        pool = self.pool.setdefault(kin.name, [])
        while len(pool) < n:
            pool.append(self.p.loadURDF(str(kin.urdf), kin.T_world_base[:3, 3],
                                        Rotation.from_matrix(kin.T_world_base[:3, :3]).as_quat(), useFixedBase=True,
                                        flags=self.p.URDF_USE_SELF_COLLISION, physicsClientId=self.cid))
        return pool[:n]

    # Collision groups: the moving arm and its held part (1) against each other and the static world (2); static
    # bodies never against each other, so pybullet does not compute table-part contacts on every check.
    MOVING, STATIC = 1, 2

    def filter(self, bid: int, group: int, mask: int) -> None:
        p = self.p
        for link in range(-1, p.getNumJoints(bid, physicsClientId=self.cid)):
            p.setCollisionFilterGroupMask(bid, link, group, mask, physicsClientId=self.cid)

    def park_all(self) -> None:
        k = 0
        for pool in self.pool.values():
            for rid in pool:
                k += 1  # parked 5 m apart, far below the cell, colliding with nothing
                self.p.resetBasePositionAndOrientation(rid, [5.0 * k, 0, -100.0], [0, 0, 0, 1], physicsClientId=self.cid)
                self.filter(rid, 0, 0)
        for b in self.bodies:
            self.p.removeBody(b, physicsClientId=self.cid)
        self.bodies = []


class PybulletChecker:
    """The same check with pybullet's contact queries, for comparison (same geometry sources, same exclusions)."""

    name = "pybullet"

    def __init__(self, kin: ArmKinematics, scene: CollisionScene, *, self_exclusions: frozenset | None = None) -> None:
        self.world = _PybulletWorld.get()
        self.p = self.world.p
        self.cid = self.world.cid
        self.kin = kin
        self.scene = scene
        self.n_checks = 0
        self.check_time = 0.0
        self.excl = self_exclusions if self_exclusions is not None else self_collision_exclusions(kin)
        self._activate()

    def _activate(self) -> None:
        """Make this checker's scene the one in the shared pybullet world."""
        w, p, c = self.world, self.p, self.cid
        if w.active is self:
            return
        w.park_all()
        w.active = self
        from scipy.spatial.transform import Rotation

        self.robot = w.robots(self.kin, 1)[0]
        p.resetBasePositionAndOrientation(self.robot, self.kin.T_world_base[:3, 3],
                                          Rotation.from_matrix(self.kin.T_world_base[:3, :3]).as_quat(), physicsClientId=c)
        self.links = {p.getJointInfo(self.robot, j, physicsClientId=c)[12].decode(): j
                      for j in range(p.getNumJoints(self.robot, physicsClientId=c))}
        self.link_names = {v: k for k, v in self.links.items()}
        self.statics: list[tuple[int, str]] = []
        for b in self.scene.bodies:
            self.statics.append((self._body(b, b.T_world_body), b.id))
        self.others: list[int] = []
        for oa in self.scene.other_arms:
            for rid, q in zip(w.robots(oa.kin, len(oa.configurations)), oa.configurations):
                p.resetBasePositionAndOrientation(rid, oa.kin.T_world_base[:3, 3],
                                                  Rotation.from_matrix(oa.kin.T_world_base[:3, :3]).as_quat(),
                                                  physicsClientId=c)
                self._set(rid, oa.kin, q, oa.gripper)
                w.filter(rid, w.STATIC, w.MOVING)
                self.others.append(rid)
                if oa.held is not None:
                    self.others.append(self._body(oa.held.body, oa.kin.fk(q) @ oa.held.T_tool_body))
        for sid, _ in self.statics:
            w.filter(sid, w.STATIC, w.MOVING)
        for oid in self.others:
            w.filter(oid, w.STATIC, w.MOVING)
        w.filter(self.robot, w.MOVING, w.MOVING | w.STATIC)
        self.held = None
        if self.scene.held is not None:
            self.held = self._body(self.scene.held.body, np.eye(4))
            w.filter(self.held, w.MOVING, w.MOVING | w.STATIC)
        self._set(self.robot, self.kin, self.kin.arm.home, self.scene.gripper)

    def _body(self, b: Body, T: np.ndarray) -> int:
        p, c = self.p, self.cid
        if b.box is not None:
            shapes = [p.createCollisionShape(p.GEOM_BOX, halfExtents=list(np.asarray(b.box) / 2), physicsClientId=c)]
        else:
            sets = [b.all_points()] if b.points is not None else b.vertex_sets()
            shapes = [p.createCollisionShape(p.GEOM_MESH, vertices=np.asarray(v, float).tolist(), physicsClientId=c)
                      for v in sets]
        if len(shapes) == 1:
            bid = p.createMultiBody(0, shapes[0], physicsClientId=c)
        else:
            bid = p.createMultiBody(0, shapes[0], linkMasses=[0] * (len(shapes) - 1), linkCollisionShapeIndices=shapes[1:],
                                    linkVisualShapeIndices=[-1] * (len(shapes) - 1),
                                    linkPositions=[[0, 0, 0]] * (len(shapes) - 1),
                                    linkOrientations=[[0, 0, 0, 1]] * (len(shapes) - 1),
                                    linkInertialFramePositions=[[0, 0, 0]] * (len(shapes) - 1),
                                    linkInertialFrameOrientations=[[0, 0, 0, 1]] * (len(shapes) - 1),
                                    linkParentIndices=[0] * (len(shapes) - 1),
                                    linkJointTypes=[p.JOINT_FIXED] * (len(shapes) - 1),
                                    linkJointAxis=[[0, 0, 1]] * (len(shapes) - 1), physicsClientId=c)
        self.world.bodies.append(bid)
        self._place(bid, T)
        return bid

    def _place(self, bid: int, T: np.ndarray) -> None:
        from scipy.spatial.transform import Rotation

        self.p.resetBasePositionAndOrientation(bid, T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat(),
                                               physicsClientId=self.cid)

    def _set(self, rid: int, kin: ArmKinematics, q: np.ndarray, gripper: float) -> None:
        p, c = self.p, self.cid
        for i in range(6):
            p.resetJointState(rid, i + 1, float(q[i]), physicsClientId=c)  # joint1..6 follow the fixed world joint
        for j in range(7, p.getNumJoints(rid, physicsClientId=c)):
            if p.getJointInfo(rid, j, physicsClientId=c)[2] == p.JOINT_REVOLUTE:
                p.resetJointState(rid, j, float(gripper), physicsClientId=c)

    def colliding_pairs(self, q: np.ndarray) -> list[tuple[str, str]]:
        p, c = self.p, self.cid
        self._activate()
        self._set(self.robot, self.kin, q, self.scene.gripper)
        held_id = self.scene.held.body.id if self.scene.held is not None else None
        if self.held is not None:
            self._place(self.held, self.kin.fk(q) @ self.scene.held.T_tool_body)
        p.performCollisionDetection(physicsClientId=c)
        out = set()
        for cp in p.getContactPoints(bodyA=self.robot, physicsClientId=c):
            if cp[8] > 0.0:
                continue
            a = self.link_names.get(cp[3], "world")
            if cp[2] == self.robot:
                b = self.link_names.get(cp[4], "world")
                if a != b and frozenset((a, b)) not in self.excl:
                    out.add(tuple(sorted((a, b))))
                continue
            if cp[2] == self.held:
                if a not in GRIPPER_LINKS and a != "link6":
                    out.add(tuple(sorted((a, held_id))))
                continue
            other = self._static_name(cp[2])
            if other is None or (a == "link_base" and other == TABLE_ID):
                continue
            if self.scene.allows("arm", other) or (a in GRIPPER_LINKS and self.scene.allows("gripper", other)):
                continue
            out.add(tuple(sorted((a, other))))
        if self.held is not None:
            for cp in p.getContactPoints(bodyA=self.held, physicsClientId=c):
                if cp[8] > 0.0 or cp[2] == self.robot:
                    continue
                other = self._static_name(cp[2])
                if other is not None and not self.scene.allows(held_id, other):
                    out.add(tuple(sorted((held_id, other))))
        return sorted(out)

    def _static_name(self, bid: int) -> str | None:
        for sid, name in self.statics:
            if sid == bid:
                return name
        if bid in self.others:
            return "other_arm"
        return None

    def in_collision(self, q: np.ndarray) -> bool:
        t = time.perf_counter()
        self.n_checks += 1
        hit = bool(self.colliding_pairs(q))
        self.check_time += time.perf_counter() - t
        return hit

    def close(self) -> None:
        if self.world.active is self:
            self.world.park_all()
            self.world.active = None


def make_checker(kind: str, kin: ArmKinematics, scene: CollisionScene, **kw) -> CollisionChecker:
    """'coal' (default, fast) or 'pybullet' (comparison)."""
    if kind == "coal":
        return CoalChecker(kin, scene, **kw)
    if kind == "pybullet":
        return PybulletChecker(kin, scene, **kw)
    raise ValueError(f"unknown collision checker {kind!r} (coal | pybullet)")
