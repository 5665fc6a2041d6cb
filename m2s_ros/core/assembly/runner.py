"""The assembly job, step by step, against a `CellPort` (ROS in the executive node, in-process fakes in tests).

Data flows one way: graph -> step components -> pose estimates -> world targets -> pick/place -> fasten -> verify.
What is done is saved after every fastened step, so a restarted executive resumes and never redoes a step.

The insertion is judged by the world, never by the runner's own target: a port with `judges_insertion` (the
simulator, which knows the item's design; an operator on hardware) fastens a part only at a design-consistent pose
and says how far from it the part was. Every step records those design errors; `matches_design` says whether the
whole run built the item as designed.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol, Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from m2s_ros.core.assembly import identity
from m2s_ros.core.assembly.alignment import ComponentEstimate, choose_base, pose_error, world_targets
from m2s_ros.core.assembly.run_record import RunRecord
from m2s_ros.core.assembly.symmetry import mesh_symmetries
from m2s_ros.core.geometry import invert, make_pose, pose_from_json, pose_to_json, transform_points
from m2s_ros.core.mesh import sample_surface

log = logging.getLogger(__name__)

# the `noisy` pose source: ground truth moved by this much per part (a check that wrong poses are never counted)
NOISY_POSITION = 0.05  # m, at the part's centre
NOISY_ANGLE = float(np.radians(20.0))
# a try of the insertion search that cannot be planned is skipped, not the end of the step
PLAN_FAILURES = frozenset({"no_path", "no_ik", "no_grasp", "no_straight_path", "straight_path_in_collision",
                           "trajectory_limits"})
MAX_STOPPED_TRIES = 3  # insertion-search tries in a row whose move stopped short (pressing) before the step fails


class StepFailure(Exception):
    """A step that cannot go on; `reason` is a short code (no_ik, no_path, estimate_too_far, part_dropped, ...).
    `details`: what was measured (an off_target insertion's design error)."""

    def __init__(self, reason: str, message: str, details: dict[str, Any] | None = None):
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message
        self.details = details or {}


class Cancelled(Exception):
    pass


def nearest_pose(candidates: Iterable[np.ndarray], T: np.ndarray) -> np.ndarray:
    """The candidate pose nearest `T` (metres plus a tenth of radians): a symmetric variant chosen by where it is."""
    return min(candidates, key=lambda C: sum(w * e for w, e in zip((1.0, 0.1), pose_error(C, T))))


@dataclass
class Body:
    """A rigid thing on the table: one part, or a fastened subassembly. Its frame is its first member's mesh frame."""

    id: str
    parts: list[int]
    offsets: dict[int, np.ndarray] = field(default_factory=dict)  # T_body_mesh(part)

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "parts": self.parts, "offsets": {str(k): pose_to_json(v) for k, v in self.offsets.items()}}

    @staticmethod
    def from_json(d: dict[str, Any]) -> "Body":
        return Body(d["id"], [int(p) for p in d["parts"]],
                    {int(k): pose_from_json(v) for k, v in d.get("offsets", {}).items()})


class CellPort(Protocol):
    """What the runner needs from the cell."""

    def locate(self, bodies: list[Body]) -> dict[str, np.ndarray]:
        """World pose of each body's frame (perception, or the simulator's ground truth in oracle mode)."""

    def estimate(self, step_index: int, image: Path, clouds: dict[str, np.ndarray],
                 equivalence: list[list[str]], bodies: dict[str, Body] | None = None
                 ) -> dict[str, tuple[np.ndarray, ...]]:
        """Per component: (T_cam_canon, T_body_canon[, confidence 0..1]) for the step's manual image; `bodies`
        lets the estimator render each component's own meshes."""

    def pick(self, arm: str, body: Body) -> None: ...

    def place(self, arm: str, body: Body, T_world_target: np.ndarray) -> None: ...

    # optional: plan_transfer(arms, body, target_variants, mating, at=None) -> (arm, chosen target), planning
    # ahead (with `at`: as if the body lay there, nothing kept); go_home(arm): out of the other arm's way

    def fasten(self, body: Body, to: Body) -> dict[str, Any] | None:
        """Join `body` to `to`. A port with `judges_insertion = True` lets the world judge: it returns {judge,
        matches, position_error (m), angle_error (rad), slot?, pose? (T_world of the body's frame at the design
        pose), base_part?, base_part_pose? (T_world_mesh of that part of `to` at that moment)} or raises
        StepFailure("off_target", ..., details) with nothing fastened."""

    def release(self, arm: str) -> None: ...

    # optional: `compare(body, [T_world, ...])` -> per pose {score, n_points, fitness, seen_through} on one image
    # (perception's score with no fitting: a test of hypotheses, for verification), or None
    # optional: `reinsert(arm, body, T_world_target)` backs the held, inserted part off its mate, moves it across and
    # inserts it again at T_world_target (a try of the insertion search)

    def snapshot(self, path: Path) -> None: ...


def absorbed(bodies: Iterable[Body]) -> set[str]:
    """Ids of the bodies whose parts all belong to a bigger body: merged into it, no longer things of their own (a
    port that keeps them would show a subassembly's members twice, and a part mating with it would collide)."""
    bs = list(bodies)
    return {a.id for a in bs for b in bs if a.id != b.id and set(a.parts) < set(b.parts)}


@dataclass
class StepSpec:
    index: int  # position in the feasible order, 1-based for people
    step_id: int
    components: list[list[int]]  # part ids of each child


class AssemblyRunner:
    """Runs a graph's steps on a cell; `progress(step, total, phase, message)` is called as it goes."""

    def __init__(self, *, port: CellPort, record: RunRecord, meshes: dict[int, trimesh.Trimesh],
                 graph: dict[str, Any], manual_images: dict[int, Path], arms: list[str],
                 pose_source: str = "model", position_tolerance: float = 0.03, angle_tolerance: float = 0.25,
                 points_per_component: int = 1024, seed: int = 0,
                 progress: Callable[[int, int, str, str], None] | None = None,
                 cancel: threading.Event | None = None, table_size: Sequence[float] | None = None,
                 min_pose_confidence: float = 0.5, search_step: float = 0.0, search_rings: int = 2,
                 search_layers: int = 0, arm_bases: dict[str, Sequence[float]] | None = None, reach: float | None = None):
        self.port, self.record, self.meshes, self.graph = port, record, meshes, graph
        self.manual_images, self.arms = manual_images, arms
        self.pose_source = pose_source
        self.min_confidence = min_pose_confidence
        self.tol_pos, self.tol_ang = position_tolerance, angle_tolerance
        self.n_points, self.seed = points_per_component, seed
        self.progress = progress or (lambda *a: None)
        self.cancel = cancel or threading.Event()
        # x, y extents of the table top (centred on the world origin, top at z = 0): where parts may be set down
        # for the other arm; None: no hand-over
        self.table_xy = None if table_size is None else np.asarray(table_size, float)[:2]
        # x, y of each arm's base and the horizontal reach (the layout's): a slot no arm that reaches the part's
        # place reaches costs a hand-over when identical parts are given their slots; None: travel only
        self.arm_base_xy = {} if not arm_bases or reach is None else {a: np.asarray(b, float)[:2]
                                                                       for a, b in arm_bases.items()}
        self.arm_xy = np.array(list(self.arm_base_xy.values())) if self.arm_base_xy else None
        self.reach = float(reach or 0.0)
        self.steps = [StepSpec(i + 1, int(s["id"]), [sorted(int(p) for p in c) for c in s["children"]])
                      for i, s in enumerate(graph["steps"])]
        state = record.load_state()
        self._state_keys = {k: v for k, v in state.items() if k in ("job", "job_key", "cell")}
        self.done: list[int] = [int(s) for s in state.get("done_steps", [])]
        if state.get("bodies"):
            self.bodies = {b["id"]: Body.from_json(b) for b in state["bodies"]}
        else:
            self.bodies = {f"p{p}": Body(f"p{p}", [p], {p: np.eye(4)}) for p in sorted(meshes)}
        self.fixed: set[str] = set(state.get("fixed", []))
        self.results: list[dict[str, Any]] = list(state.get("results", []))
        self._symmetry_cache: dict[tuple, list[np.ndarray]] = {}
        self._variant_cache: dict[tuple, list[np.ndarray]] = {}
        self._step_design: list[dict[str, Any]] = []  # design judgements of the step under way
        self._step: StepSpec | None = None  # the step under way, and when it started
        self._step_t0 = 0.0
        self._point_cache: dict[int, np.ndarray] = {}
        self._canonical_cache: dict[int, np.ndarray] = {}
        self.ended = False
        # the insertion search (a port with `reinsert`): offsets across the insertion axis, 0: no search
        self.search_step, self.search_rings = float(search_step), int(search_rings)
        self.search_layers = int(search_layers)  # the same pattern again, each a search_step lower
        self._step_correction: np.ndarray | None = None  # what an earlier part of this step needed to go in

    # -- bookkeeping ------------------------------------------------------------------------------------------
    def _save(self) -> None:
        self.record.save_state({
            **self._state_keys,  # what the executive keeps there (the job's key, the cell's bring-up)
            "done_steps": self.done, "bodies": [b.to_json() for b in self.bodies.values()],
            "fixed": sorted(self.fixed), "results": self.results,
            "complete": len(self.done) == len(self.steps),
            # the run returned (done or failed with a reason): only a run cut short by a crash is resumed
            "ended": self.ended,
        })

    def _body_of(self, parts: list[int]) -> Body:
        for b in self.bodies.values():
            if sorted(b.parts) == sorted(parts):
                return b
        raise StepFailure("graph_mismatch", f"no body holds exactly parts {parts}; bodies: "
                          f"{[b.parts for b in self.bodies.values()]}")

    def _step_bodies(self, components: list[list[int]]) -> list[Body]:
        """The bodies a step joins. A step cut short after some of its parts were fastened (a crash) finds those
        parts already inside another component's body: the step goes on with the bodies that hold its parts, as
        long as they hold exactly the step's parts."""
        try:
            return [self._body_of(c) for c in components]
        except StepFailure:
            wanted = sorted(p for c in components for p in c)
            holders = {b.id: b for b in self.bodies.values() for c in components if set(c) <= set(b.parts)}
            if sorted(p for b in holders.values() for p in b.parts) != wanted:
                raise
            return list(holders.values())

    def _check_cancel(self) -> None:
        if self.cancel.is_set():
            raise Cancelled()

    def body_cloud(self, body: Body) -> np.ndarray:
        """Points sampled on the body's member meshes, in the body frame (deterministic per body)."""
        rng_seed = self.seed + sum(body.parts) * 131 + len(body.parts)
        per = max(64, self.n_points // len(body.parts))
        pts = []
        for p in body.parts:
            mesh = self.meshes[p]
            samples, _ = sample_surface(mesh, per, seed=rng_seed + p)
            pts.append(transform_points(body.offsets[p], samples))
        return np.concatenate(pts, axis=0)[: self.n_points]

    def symmetries(self, body: Body) -> list[np.ndarray]:
        """Rigid symmetries of the body in its frame (identity first); cached per body and membership."""
        key = (body.id, tuple(body.parts))
        if key not in self._symmetry_cache:
            meshes = [self.meshes[p].copy().apply_transform(body.offsets[p]) for p in body.parts]
            self._symmetry_cache[key] = mesh_symmetries(meshes, seed=self.seed)
        return self._symmetry_cache[key]

    def base_variants(self, body: Body) -> list[np.ndarray]:
        """Every symmetric variant a base may be registered in (identity first): its symmetries found in its PCA
        frame and in its box frame. A square board's PCA axes lie anywhere in its plane, so the PCA frame alone
        misses its flips, and a seat registered flipped would send the legs through the table."""
        from m2s_ros.core.sim.design import mesh_shape_symmetries

        key = (body.id, tuple(body.parts))
        if key not in self._variant_cache:
            meshes = [self.meshes[p].copy().apply_transform(body.offsets[p]) for p in body.parts]
            mesh = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
            self._variant_cache[key] = mesh_shape_symmetries(mesh, seed=self.seed)
        return self._variant_cache[key]

    def body_size(self, body: Body) -> float:
        return float(sum(self.meshes[p].area for p in body.parts))

    def arm_preference(self, body: Body, body_pose: np.ndarray, target: np.ndarray | None = None) -> list[str]:
        """Arms in the order to try: with the arms' bases known, the nearest to the part and its target together
        (layout 100: a leg both arms reached went to a slot at the left arm's 0.69 m reach, and was pressed in
        30 deg askew); else the one on the part's side of the table first."""
        if len(self.arms) == 1:
            return list(self.arms)
        verts = np.concatenate([self.meshes[p].vertices for p in body.parts])
        centre = transform_points(body_pose, verts).mean(0)
        if target is not None and all(a in self.arm_base_xy for a in self.arms):
            slot = transform_points(target @ invert(body_pose), centre[None])[0]  # the part's centre, placed
            far = {a: float(np.linalg.norm(centre[:2] - b) + np.linalg.norm(slot[:2] - b))
                   for a, b in self.arm_base_xy.items()}
            return sorted(self.arms, key=lambda a: far[a])
        left = [a for a in self.arms if a.startswith("left")]
        right = [a for a in self.arms if a.startswith("right")]
        first, second = (left, right) if centre[0] < 0 else (right, left)
        return first + second + [a for a in self.arms if a not in first + second]

    # -- targets --------------------------------------------------------------------------------------------------
    def targets_for(self, step: StepSpec, comps: list[Body], base: Body,
                    poses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """World targets of the step's components. A symmetric base (a square seat seen upside down is the same
        seat) is ambiguous: its symmetric variant that keeps the result above the table is taken."""
        if self.pose_source in ("ground_truth", "noisy"):
            targets = self._ground_truth_targets(comps, base, poses)
            return self._perturbed(step, comps, base, targets) if self.pose_source == "noisy" else targets
        image = self.manual_images.get(step.step_id)
        if image is None:
            raise StepFailure("no_manual_image", f"step {step.index} has no manual image")
        clouds = {c.id: self.body_cloud(c) for c in comps}
        est = self.port.estimate(step.index, image, clouds, self._component_equivalence(comps),
                                 bodies={c.id: c for c in comps})
        missing = [c.id for c in comps if c.id not in est]
        if missing:
            raise StepFailure("estimate_failed", f"no pose for {missing}")
        # (T_cam_canon, T_mesh_canon[, confidence]): refuse before anything moves when the drawing disagrees
        conf = {cid: float(e[2]) for cid, e in est.items() if len(e) > 2 and np.isfinite(e[2])}
        low = {cid: round(v, 3) for cid, v in conf.items() if v < self.min_confidence}
        if low:
            raise StepFailure("low_confidence", f"the step drawing does not confirm the poses of {sorted(low)}: "
                              f"confidence {low} < {self.min_confidence}", {"confidence": conf})
        best, best_depth = None, -np.inf
        for S in self.base_variants(base):
            T_base = poses[base.id] @ S
            comps_est = [ComponentEstimate(c.id, T_base if c.id == base.id else poses[c.id], est[c.id][1],
                                           est[c.id][0]) for c in comps]
            try:
                targets = world_targets(comps_est, base.id)
            except ValueError as e:
                raise StepFailure("estimate_invalid", str(e)) from e
            targets[base.id] = poses[base.id]
            targets = self.assign_identical(comps, base, targets, poses)
            lowest = min((self._lowest_point(c, targets[c.id]) for c in comps if c.id != base.id), default=0.0)
            if lowest > best_depth + 1e-6:
                best, best_depth = targets, lowest
            if lowest >= -0.005:
                break
        return best

    def _ground_truth_targets(self, comps: list[Body], base: Body, poses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Targets from the assembled item itself (every part's mesh frame coincides when assembled).

        Where the item sits is fixed by registering it to the base as it really is: each member's frame, under
        each of its symmetries, is a candidate for the item frame; the one whose assembled members cover the
        base's real members (Chamfer) and keeps the rest above the table wins.
        """
        actual = np.concatenate([transform_points(poses[base.id] @ base.offsets[p], self._points(p)) for p in base.parts])
        tree = cKDTree(actual)
        # a symmetric variant moves points along the surface: tolerate the sampling's own spacing
        spacing = float(np.sqrt(sum(self.meshes[p].area for p in base.parts) / len(actual)))
        tol = max(0.005, 1.5 * spacing)
        best, best_key = None, None
        later = self._later_twins(comps, poses)
        for p in base.parts:
            # whichever symmetric variant the base was registered in, the one that keeps the item above the
            # table is among these
            for S in self.base_variants(Body(f"p{p}", [p], {p: np.eye(4)})):
                T_item = poses[base.id] @ base.offsets[p] @ S
                assembled = np.concatenate([transform_points(T_item, self._points(q)) for q in base.parts])
                fit = float(np.mean(tree.query(assembled)[0]))
                targets = {c.id: T_item @ invert(c.offsets[c.parts[0]]) for c in comps if c.id != base.id}
                targets = self.assign_identical(comps, base, targets, poses)
                lowest = min((self._lowest_point(c, targets[c.id]) for c in comps if c.id != base.id), default=0.0)
                travel = sum(self._slot_cost(self._centre(c.parts[0], poses[c.id]),
                                             self._centre(c.parts[0], targets[c.id]))
                             for c in comps if c.id != base.id)
                # and the slots it leaves to the movers' twins of later steps, from where they lie: two legs put
                # on the right arm's side left a leg only the right arm reached two slots it could not place in
                travel += self._twin_travel(later, {b.id: T_item @ invert(b.offsets[b.parts[0]]) for b in later},
                                            poses)
                # fits the real base first, then above the table, then the least travel: symmetric variants of
                # the base fit equally well, and the one that brings each slot to the side its part lies on leaves
                # each arm the slots it can reach
                key = (fit > tol, round(-min(lowest, 0.0), 3), round(travel, 3), fit)
                if best_key is None or key < best_key:
                    best, best_key = targets, key
        best[base.id] = poses[base.id]
        return best

    def _later_twins(self, comps: list[Body], poses: dict[str, np.ndarray]) -> list[Body]:
        """Loose one-part bodies of later steps identical to one of this step's movers."""
        ids = {c.id for c in comps}
        loose = {b.id: b.parts for b in self.bodies.values() if len(b.parts) == 1 and b.id in poses}
        classes = identity.identical_classes(loose, self.graph.get("equivalence", []))
        return [self.bodies[i] for g in classes if ids & set(g) for i in g if i not in ids]

    def _slot_cost(self, here: np.ndarray, slot: np.ndarray, hand_over: float = 1.0) -> float:
        """Horizontal travel from `here` to `slot`, plus `hand_over` (m) when no arm reaches both."""
        d = float(np.linalg.norm((np.asarray(slot) - np.asarray(here))[:2]))
        if self.arm_xy is None:
            return d
        near = lambda p: np.linalg.norm(self.arm_xy - np.asarray(p)[:2], axis=1) <= self.reach  # noqa: E731
        return d + (0.0 if np.any(near(here) & near(slot)) else hand_over)

    def _twin_travel(self, twins: list[Body], slots: dict[str, np.ndarray], poses: dict[str, np.ndarray]) -> float:
        """The least total `_slot_cost` of `twins` from where they lie to `slots`, matched among themselves."""
        if not twins:
            return 0.0
        from scipy.optimize import linear_sum_assignment

        here = [self._centre(b.parts[0], poses[b.id]) for b in twins]
        there = [self._centre(b.parts[0], slots[b.id]) for b in twins]
        cost = np.array([[self._slot_cost(h, t) for t in there] for h in here])
        rows, cols = linear_sum_assignment(cost)
        return float(cost[rows, cols].sum())

    def _perturbed(self, step: StepSpec, comps: list[Body], base: Body,
                   targets: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The `noisy` source: each mover's target moved NOISY_POSITION in a random direction and turned NOISY_ANGLE
        about a random axis through its centre (seeded by the job seed, the step and the part)."""
        out = dict(targets)
        for c in comps:
            if c.id == base.id:
                continue
            rng = np.random.default_rng([int(self.seed), step.index, *c.parts])
            d, axis = rng.normal(size=3), rng.normal(size=3)
            d, axis = d / np.linalg.norm(d), axis / np.linalg.norm(axis)
            centre = self._centre(c.parts[0], targets[c.id] @ c.offsets[c.parts[0]])
            R = make_pose(np.zeros(3), Rotation.from_rotvec(NOISY_ANGLE * axis).as_quat())
            out[c.id] = make_pose(centre + NOISY_POSITION * d) @ R @ make_pose(-centre) @ targets[c.id]
        return out

    def _base_in_place(self, base: Body, poses: dict[str, np.ndarray]) -> None:
        """A loose base is built where both arms reach, between their bases: of the loose parts identical to it, the
        one lying nearest there becomes the base (identities swapped). Perception tells identical parts apart only
        by order, and SUNDVIK's first side frame came out as the one standing in a rack, not the one on the table."""
        if base.id in self.fixed or len(base.parts) != 1 or self.arm_xy is None or base.id not in poses:
            return
        group = next((g for g in self.graph.get("equivalence", []) if base.parts[0] in g), [])
        twins = [b for b in self.bodies.values() if b.id != base.id and len(b.parts) == 1 and b.parts[0] in group
                 and b.id not in self.fixed and b.id in poses]
        middle = self.arm_xy.mean(axis=0)
        def off(b: Body) -> float:
            return float(np.linalg.norm(self._centre(b.parts[0], poses[b.id])[:2] - middle))
        best = min(twins, key=off, default=None)
        if best is None or off(best) >= off(base) - 0.05:
            return
        p, q = base.parts[0], best.parts[0]
        poses[base.id], poses[best.id] = (identity.pose_as_part(poses[best.id], q, p, self.meshes),
                                          identity.pose_as_part(poses[base.id], p, q, self.meshes))
        expect = getattr(self.port, "expect", None)
        if expect:
            expect(base.id, poses[base.id])
            expect(best.id, poses[best.id])
        self.record.event("base_swapped", base=base.id, twin=best.id)

    def assign_identical(self, comps: list[Body], base: Body, targets: dict[str, np.ndarray],
                         poses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Identical movers may trade targets (identity.assign_identical: the slot nearest to where each lies)."""
        movers = {c.id: c for c in comps if c.id != base.id}
        classes = [[i for i in group if i in movers] for group in self._component_equivalence(comps)]
        return identity.assign_identical(classes, {i: movers[i].parts[0] for g in classes for i in g}, targets,
                                         poses, self.meshes, self._canonical_cache)

    def _centre(self, part: int, T_world_part: np.ndarray) -> np.ndarray:
        return identity.part_centre(self.meshes[part], T_world_part)

    def _points(self, part: int, n: int = 1024) -> np.ndarray:
        if part not in self._point_cache:
            self._point_cache[part] = sample_surface(self.meshes[part], n, seed=self.seed + part)[0]
        return self._point_cache[part]

    def _lowest_point(self, body: Body, T_world_body: np.ndarray) -> float:
        verts = np.concatenate([transform_points(T_world_body @ body.offsets[p], self.meshes[p].vertices)
                                for p in body.parts])
        return float(verts[:, 2].min())

    def _component_equivalence(self, comps: list[Body]) -> list[list[str]]:
        return identity.identical_classes({c.id: c.parts for c in comps}, self.graph.get("equivalence", []))

    def _sane_target(self, body: Body, target: np.ndarray, base_pose: np.ndarray) -> None:
        lowest = self._lowest_point(body, target)
        if lowest < -0.02:
            raise StepFailure("estimate_too_far", f"{body.id}'s target would be {-lowest:.3f} m inside the table")
        if np.linalg.norm(target[:3, 3] - base_pose[:3, 3]) > 3.0:
            raise StepFailure("estimate_too_far", f"{body.id}'s target is {np.linalg.norm(target[:3, 3]):.2f} m away")

    # -- hand-over through the table -------------------------------------------------------------------------------
    def staging_spots(self, c: Body, T_now: np.ndarray, slot: np.ndarray, others: list[np.ndarray],
                      clearance: float = 0.03, edge: float = 0.02, step: float = 0.05,
                      max_spots: int = 8, min_apart: float = 0.08) -> list[np.ndarray]:
        """Poses of `c` lying as it lies now, moved (and turned a quarter about z) to free places on the table,
        those on the centre line between the arms and near its slot first, at least `min_apart` apart. `others`:
        world vertices of everything else there."""
        verts = np.concatenate([transform_points(T_now @ c.offsets[p], self.meshes[p].vertices) for p in c.parts])
        centre = verts.mean(0)
        half = self.table_xy / 2 - edge
        boxes = [(o[:, :2].min(0) - clearance, o[:, :2].max(0) + clearance) for o in others if len(o)]
        scored = []
        for yaw in (0.0, np.pi / 2):
            R = make_pose(np.zeros(3), Rotation.from_euler("z", yaw).as_quat())
            for x in np.arange(-half[0], half[0] + 1e-9, step):
                for y in np.arange(-half[1], half[1] + 1e-9, step):
                    M = make_pose([x, y, 0.0]) @ R @ make_pose([-centre[0], -centre[1], 0.0])
                    xy = transform_points(M, verts)[:, :2]
                    lo, hi = xy.min(0), xy.max(0)
                    if np.any(lo < -half) or np.any(hi > half):
                        continue
                    if any(np.all(lo <= bh) and np.all(hi >= bl) for bl, bh in boxes):
                        continue
                    # the arms stand at the table's two short ends: both reach best along its centre line
                    score = abs(x) + 0.25 * float(np.linalg.norm([x - slot[0], y - slot[1]]))
                    scored.append((float(score), M @ T_now))
        scored.sort(key=lambda d: d[0])
        # spread out: neighbouring grid spots fail for the same reason (the same obstacle, the same reach limit)
        out: list[np.ndarray] = []
        for _, T in scored:
            if all(np.linalg.norm(T[:2, 3] - o[:2, 3]) >= min_apart for o in out):
                out.append(T)
                if len(out) == max_spots:
                    break
        return out

    def _hand_over(self, k: int, total: int, c: Body, arms: list[str], variants: list[np.ndarray], base: Body,
                   poses: dict[str, np.ndarray]) -> bool:
        """Set `c` down on a free spot from which an arm can take it to its slot, with an arm that can reach it
        now. True when done (the caller plans the transfer again); False when no spot works."""
        if self.table_xy is None or len(arms) < 2:
            return False
        plan_transfer = self.port.plan_transfer
        others = [np.concatenate([transform_points(poses[b.id] @ b.offsets[p], self.meshes[p].vertices)
                                  for p in b.parts]) for b in self.bodies.values() if b.id != c.id and b.id in poses]
        slot = self._centre(c.parts[0], variants[0] @ c.offsets[c.parts[0]])
        spots = self.staging_spots(c, poses[c.id], slot, others)
        why: dict[str, int] = {}
        for spot in spots:
            try:  # from the spot, can an arm take it to its slot? (planned with the part imagined there)
                placer, _ = plan_transfer(arms, c, variants, mating=[base.id], at=spot)
            except StepFailure as e:
                why[f"to_slot:{e.reason}"] = why.get(f"to_slot:{e.reason}", 0) + 1
                continue
            try:  # the other arm sets it down there, the placer holds still out of its way
                setter, spot = plan_transfer([a for a in arms if a != placer] + [placer], c, [spot], mating=[])
            except StepFailure as e:
                why[f"set_down:{e.reason}"] = why.get(f"set_down:{e.reason}", 0) + 1
                continue
            self.record.event("hand_over", body=c.id, by=setter, to=placer, spot=pose_to_json(spot))
            self.progress(k - 1, total, "hand_over", f"step {k}: {setter} sets {c.id} down for {placer}")
            self.port.pick(setter, c)
            self._check_cancel()
            self.port.place(setter, c, spot)
            self.port.release(setter)
            home = getattr(self.port, "go_home", None)
            if home:
                home(setter)
            expect = getattr(self.port, "expect", None)
            if expect:
                expect(c.id, spot)
            now = self.port.locate(list(self.bodies.values()))
            if c.id not in now:
                raise StepFailure("part_dropped", f"{c.id} was not seen after setting it down for {placer}")
            poses.update(now)
            return True
        self.record.event("hand_over_failed", body=c.id, spots=len(spots), reasons=why)
        return False

    # -- the job --------------------------------------------------------------------------------------------------
    def _merge(self, c: Body, base: Body, T_base_c: np.ndarray) -> None:
        """`c` joins `base`: the new body keeps the base's frame; members keep their pose relative to it. Saved at
        once: a fastened part is final, and a crash later in the step must not pick it again."""
        for p in c.parts:
            base.offsets[p] = T_base_c @ c.offsets[p]
        base.parts = sorted(base.parts + c.parts)
        del self.bodies[c.id]
        step = self._step
        if step is not None:  # the step's judgements so far: a resumed step keeps them
            self.results = [r for r in self.results if r.get("index") != step.index] + [
                {"index": step.index, "step_id": step.step_id, "components": step.components,
                 "status": "in_progress", "design": list(self._step_design)}]
        self._save()

    def _fasten_judged(self, k: int, total: int, arm: str, c: Body, base: Body, target: np.ndarray,
                       T_world_base: np.ndarray) -> None:
        """The world judges the insertion (the simulator against the item's design, an operator on hardware): the
        part is fastened at a design pose, or the step fails off_target with the measured error, nothing fastened."""
        self.progress(k - 1, total, "fasten", f"step {k}: fastening {c.id} to {base.id}")
        try:
            judged = self._fasten_searching(k, total, arm, c, base, target)
        except StepFailure as e:
            if e.details:
                self._record_design(k, c, base, e.details, matches=False)
            try:
                self.port.release(arm)
            except StepFailure as r:  # the world's verdict is the step's reason; the arm's trouble goes on record
                self.record.event("release_failed", step=k, arm=arm, reason=f"{r.reason}: {r.message}")
            raise
        self.port.release(arm)
        entry = self._record_design(k, c, base, judged, matches=judged.get("matches"))
        if entry["matches"] is False:
            raise StepFailure("off_target", f"{c.id} was fastened {entry.get('position_error_mm')} mm / "
                              f"{entry.get('angle_error_deg')} deg from its design pose")
        # where the world put it: its design pose (the runner's target when the judge does not say)
        achieved = judged.get("pose")
        if achieved is None:
            achieved = target
        else:  # the symmetric variant of the body frame nearest to the target: the same shape in the same place
            achieved = nearest_pose((achieved @ S for S in self.symmetries(c)), target)
        expect = getattr(self.port, "expect", None)
        if expect:
            expect(c.id, achieved)
        self.progress(k - 1, total, "verify", f"step {k}: checking where {c.id} ended")
        now = self.port.locate(list(self.bodies.values()))
        dp, da = (0.0, 0.0) if c.id not in now else min(
            (pose_error(now[c.id], achieved @ S) for S in self.symmetries(c)), key=lambda e: e[0] + 0.1 * e[1])
        if c.id not in now:
            # the world fastened it at its design pose; the camera does not see it (a box's slat, edge-on to it)
            self.record.event("verify_unseen", step=k, part=c.id)
        elif dp > 2 * self.tol_pos or da > 2 * self.tol_ang:  # perception noise on top of the capture range
            twin = self._twin_at(c, base, T_world_base, now[c.id])
            if twin is not None:
                # perception cannot tell identical parts apart: what it called c is c's twin, already in the base,
                # where the twin was fastened; the world's verdict on c stands
                self.record.event("verify_twin", step=k, part=c.id, seen_as=twin, error_mm=round(dp * 1000, 1))
            else:
                self._verify_there(k, c, achieved, now[c.id], dp, da)
        elif len(c.parts) == 1 and not judged.get("search_tries") and self.search_step > 0:
            # in at the first try, but seen some mm from its target: the step's next parts share that error (the
            # base's pose, the drawing's), so their search starts there
            p = c.parts[0]
            seen = nearest_pose((now[c.id] @ S for S in self.symmetries(c)), target)
            delta = self._centre(p, seen) - self._centre(p, target)
            delta[2] = 0.0
            if np.linalg.norm(delta) > 0.003:
                self._step_correction = delta
        # fastened at its design pose relative to the base where the world says the base then was (pressing may
        # have moved it): its part q's mesh frame in the symmetric variant perception registered the base in
        T_base = T_world_base
        if judged.get("base_part_pose") is not None:
            q = int(judged["base_part"])
            part = Body(f"part{q}", [q], {q: np.eye(4)})
            T_base = nearest_pose((judged["base_part_pose"] @ S @ invert(base.offsets[q])
                                   for S in self.base_variants(part)), T_world_base)
        self._merge(c, base, invert(T_base) @ achieved)
        if expect:
            # the grown base lies where it lay at the step's start, in the symmetric variant its new members were
            # merged in: the verification above registered its old model (without c) against the new shape and may
            # have turned it by a symmetry of the old one (two legs of three). Not T_base: that is the base pushed
            # (and tilted) by the pressing, before the clamp sprang back
            expect(base.id, T_world_base)

    def search_offsets(self) -> list[np.ndarray]:
        """World offsets (m) across the insertion axis (straight down): first what an earlier part of this step needed
        (the offset it went in at, or where it was seen gone in less its target), then rings of 6, 12, ... points
        `search_step` apart; then, `search_layers` times, the centre and the rings again, each layer a `search_step`
        lower. The insertion stops where its target is, and a target too high leaves the part above its slot: a
        box slat 10 mm high and 17 mm aside was refused at every offset of the level rings (layout 100, session 14);
        a target too low is harmless, the part is stopped on its mate. The world's measured error never steers it."""
        out = []
        if self._step_correction is not None:
            out.append(self._step_correction)
        ring = [r * self.search_step * np.array([np.cos(a), np.sin(a), 0.0])
                for r in range(1, self.search_rings + 1) for a in np.arange(6 * r) * 2 * np.pi / (6 * r)]
        out += ring
        for k in range(1, self.search_layers + 1):
            down = np.array([0.0, 0.0, -k * self.search_step])
            out += [down] + [o + down for o in ring]
        return out

    def _fasten_searching(self, k: int, total: int, arm: str, c: Body, base: Body, target: np.ndarray
                          ) -> dict[str, Any]:
        """The world's verdict on the insertion. When it refuses off_target and the port can re-insert, a
        peg-in-hole search, as a compliant insertion finds its hole: the part is backed off and inserted again at
        fixed offsets across the insertion axis until the world takes it. Only the world's yes or no is used."""
        reinsert = getattr(self.port, "reinsert", None)
        try:
            judged = self.port.fasten(c, base) or {}
        except StepFailure as e:
            if e.reason != "off_target" or reinsert is None or self.search_step <= 0:
                raise
            first = e
            judged = None
        tries, found, stopped = 0, None, 0
        errors: list[list[float]] = []  # the world's error at each refusal (mm, deg): for the record only
        if judged is None:
            self.progress(k - 1, total, "search", f"step {k}: {c.id} did not go in; searching around its target")
            for offset in self.search_offsets():
                self._check_cancel()
                tries += 1
                try:
                    reinsert(arm, c, make_pose(offset) @ target)
                    judged = self.port.fasten(c, base) or {}
                except StepFailure as e:
                    if e.reason == "off_target" or e.reason in PLAN_FAILURES:
                        if e.details and e.details.get("position_error") is not None:
                            errors.append([round(1e3 * float(e.details["position_error"]), 1),
                                           round(float(np.degrees(e.details.get("angle_error") or 0.0)), 1)])
                        stopped = 0
                        continue  # not here (or that offset cannot be reached): the next one
                    if e.reason == "execution_failed" and "goal_not_reached" in e.message \
                            and stopped < MAX_STOPPED_TRIES:
                        # the arm stopped short, the part pressing on a mate (a box slat on an end panel, 40 N,
                        # layout 110): that offset is blocked; the next try is planned from where the arm stands
                        stopped += 1
                        self.record.event("search_try_stopped", step=k, body=c.id, attempt=tries, message=e.message)
                        continue
                    raise
                stopped = 0
                found = offset
                break
            if found is not None:  # the step's next parts share the base's pose (and its error): tried first
                self._step_correction = found
            # the world's first refusal, for the record only (the search uses nothing but yes or no)
            refused = {f"first_{key}": first.details[key] for key in ("position_error", "angle_error")
                       if first.details and first.details.get(key) is not None}
            self.record.event("insertion_search", step=k, body=c.id, tries=tries, found=found is not None, **refused,
                              refusals_mm_deg=errors,
                              **({"offset_mm": [round(1e3 * float(v), 1) for v in found]} if found is not None else {}))
            if judged is None:
                raise first
            judged = {**judged, "search_tries": tries}
        return judged

    def _verify_there(self, k: int, c: Body, achieved: np.ndarray, T_seen: np.ndarray, dp: float, da: float
                      ) -> None:
        """The scene's detection put `c` far from where the world fastened it. A part among its mates can be
        registered slid along a direction the image does not fix (a slat whose end hides behind the end panel), so
        the two hypotheses are scored against one image (the port's `compare`): where the world fastened it stands
        when it explains the image at least as well as the detection, with enough of it seen."""
        seen = f"{c.id} seen {dp * 1000:.0f} mm / {np.degrees(da):.1f} deg from where it was fastened"
        compare = getattr(self.port, "compare", None)
        scores = compare(c, [achieved, T_seen]) if compare else None
        if not scores:
            raise StepFailure("verify_failed", seen)
        there, det = scores
        if not identity.hypothesis_holds(there, det):
            raise StepFailure("verify_failed", f"{seen}; the image prefers that (score {det['score']:.0f} against "
                              f"{there['score']:.0f} where it was fastened, {there['n_points']} points there)")
        self.record.event("verify_compared", step=k, part=c.id, detected_mm=round(dp * 1000, 1),
                          score_fastened=round(there["score"], 1), score_detected=round(det["score"], 1),
                          points_fastened=there["n_points"])

    def _twin_at(self, c: Body, base: Body, T_world_base: np.ndarray, T_seen: np.ndarray) -> str | None:
        """The part of `base` identical to one-part body `c` whose place `c` was seen at (centroids within the
        verification tolerance), or None."""
        if len(c.parts) != 1:
            return None
        i = c.parts[0]
        group = next((set(g) for g in self.graph.get("equivalence", []) if i in g), {i})
        seen = identity.part_centre(self.meshes[i], T_seen @ c.offsets[i])
        for p in base.parts:
            if p != i and p in group:
                there = identity.part_centre(self.meshes[p], T_world_base @ base.offsets[p])
                if np.linalg.norm(seen - there) <= 2 * self.tol_pos:
                    return identity.body_id(p)
        return None

    def _record_design(self, k: int, c: Body, base: Body, judged: dict[str, Any],
                       matches: bool | None) -> dict[str, Any]:
        """One fastened (or refused) part's error against the design, into the step's record and events.jsonl."""
        entry: dict[str, Any] = {"part": c.id, "to": base.id, "judge": judged.get("judge", "world"),
                                 "matches": matches}
        if judged.get("position_error") is not None:
            entry["position_error_mm"] = round(1e3 * float(judged["position_error"]), 2)
        if judged.get("angle_error") is not None:
            entry["angle_error_deg"] = round(float(np.degrees(judged["angle_error"])), 2)
        for key in ("slot", "sim_part", "sim_to", "search_tries"):
            if judged.get(key) is not None:
                entry[key] = judged[key]
        self._step_design.append(entry)
        self.record.event("design_check", step=k, **entry)
        return entry

    def _place_measured(self, k: int, total: int, arm: str, c: Body, base: Body, target: np.ndarray) -> None:
        """Without an insertion check: look where the part is, fasten if close, keep the measured relation."""
        expect = getattr(self.port, "expect", None)
        if expect:
            expect(c.id, target)  # where the placed part should be seen (identity of identical parts)
        self.progress(k - 1, total, "verify", f"step {k}: checking where {c.id} ended")
        now = self.port.locate(list(self.bodies.values()))
        if c.id not in now or base.id not in now:
            self.port.release(arm)
            raise StepFailure("part_dropped", f"{c.id} was not seen after placing")
        # a symmetric part seen in a symmetric pose is where it should be
        dp, da = min((pose_error(now[c.id], target @ S) for S in self.symmetries(c)), key=lambda e: e[0] + 0.1 * e[1])
        # no judge of the design here: the runner's own target is all there is (matches stays unknown)
        judged = {"judge": "runner_target", "position_error": dp, "angle_error": da}
        if dp > self.tol_pos or da > self.tol_ang:
            self._record_design(k, c, base, judged, matches=None)
            self.port.release(arm)
            raise StepFailure("off_target", f"{c.id} seen {dp * 1000:.0f} mm / {np.degrees(da):.1f} deg from its target")
        self.progress(k - 1, total, "fasten", f"step {k}: fastening {c.id} to {base.id}")
        self.port.fasten(c, base)
        self.port.release(arm)
        self._record_design(k, c, base, judged, matches=None)
        self._merge(c, base, invert(now[base.id]) @ now[c.id])

    def run(self) -> dict[str, Any]:
        total = len(self.steps)
        self.record.event("run_start", steps_total=total, resumed_steps=len(self.done))
        self.progress(len(self.done), total, "start", f"{len(self.done)} of {total} steps already done")
        failed = None
        for step in self.steps:
            if step.step_id in self.done:
                continue
            t0 = time.monotonic()
            # a step resumed after a failure keeps the judgements of the parts it had fastened
            prev = next((r for r in self.results if r.get("index") == step.index), {})
            self._step_design = [d for d in prev.get("design", []) if d.get("matches") is True]
            try:
                self._check_cancel()
                self._step_t0, self._step = t0, step
                self.run_step(step, total)
                result = self._done_result(step)
            except Cancelled:
                self.record.event("cancelled", step=step.index)
                self.progress(len(self.done), total, "cancelled", f"cancelled during step {step.index}")
                failed = {"index": step.index, "status": "cancelled", "reason": "cancelled"}
                break
            except StepFailure as e:
                result = {"index": step.index, "step_id": step.step_id, "components": step.components,
                          "status": "failed", "reason": f"{e.reason}: {e.message}",
                          "seconds": round(time.monotonic() - t0, 1)}
                failed = result
            result.update(self._step_judged())
            snap = f"steps/step_{step.index}_cell.png"
            try:
                self.port.snapshot(self.record.path(snap))
                result["snapshot"] = snap
            except Exception as e:  # noqa: BLE001 - a missing picture must not end the run
                log.warning("snapshot failed: %s", e)
            img = self.manual_images.get(step.step_id)
            if img is not None and self.record.copy_in(img, f"steps/step_{step.index}_manual.png"):
                result["manual_image"] = f"steps/step_{step.index}_manual.png"
            self.results = [r for r in self.results if r.get("index") != step.index] + [result]
            self.record.event("step_end", **result)
            self._save()
            if failed:
                self.progress(len(self.done), total, "failed", f"step {step.index} failed: {failed['reason']}")
                break
        done = len(self.done)
        self.ended = True
        self._save()
        summary = {"steps_done": done, "steps_total": total, "failed": failed,
                   "matches_design": self.matches_design(), "design": self.design_summary()}
        self.record.event("run_end", **summary)
        self.progress(done, total, "finished" if done == total else "stopped", f"{done} of {total} steps done")
        return summary

    def _done_result(self, step: StepSpec) -> dict[str, Any]:
        return {"index": step.index, "step_id": step.step_id, "components": step.components, "status": "done",
                "seconds": round(time.monotonic() - self._step_t0, 1), **self._step_judged()}

    def _step_judged(self) -> dict[str, Any]:
        """The step's design judgements so far, and whether they all match (none: not matched)."""
        return {"design": list(self._step_design),
                "matches_design": bool(self._step_design) and all(d["matches"] is True for d in self._step_design)}

    def matches_design(self) -> bool:
        """The whole item built as designed: every step done, every fastened part judged at a design pose."""
        done = [r for r in self.results if r.get("status") == "done"]
        return (len(self.done) == len(self.steps) and len(done) == len(self.steps)
                and all(r.get("matches_design") is True for r in done))

    def design_summary(self) -> list[dict[str, Any]]:
        """Per step (in order): its status and each fastened part's error against the design."""
        return [{"index": r.get("index"), "status": r.get("status"), "matches_design": r.get("matches_design"),
                 "parts": r.get("design", [])} for r in sorted(self.results, key=lambda r: r.get("index", 0))]

    def _plan_transfer(self, k: int, total: int, c: Body, base: Body, target: np.ndarray,
                       poses: dict[str, np.ndarray]) -> tuple[str, np.ndarray]:
        """(arm, target variant) for moving `c` from where it lies to `target` (any symmetric variant of it)."""
        arms = self.arm_preference(c, poses[c.id], target)
        # any symmetric equivalent of the target is the same result; the arm may take the one it can reach
        variants = [target @ S for S in self.symmetries(c)]
        # a port that can plan ahead picks the arm whose pick *and* place are feasible (grasps fix the hold)
        plan_transfer = getattr(self.port, "plan_transfer", None)
        if not plan_transfer:
            return arms[0], target
        try:
            return plan_transfer(arms, c, variants, mating=[base.id])
        except StepFailure as e:
            # one arm may reach the part and the other its slot (or none its slot from where the part lies and
            # holds it: no_ik): set it down where both can
            if e.reason not in ("no_path", "no_grasp", "no_ik") or not self._hand_over(
                    k, total, c, arms, variants, base, poses):
                raise
            return plan_transfer(arms, c, variants, mating=[base.id])

    def run_step(self, step: StepSpec, total: int) -> None:
        k = step.index
        self._step_correction = None
        self.progress(k - 1, total, "perceive", f"step {k}: locating components {step.components}")
        comps = self._step_bodies(step.components)
        poses = self.port.locate(list(self.bodies.values()))
        for c in comps:
            if c.id not in poses:
                raise StepFailure("not_found", f"perception did not find {c.id} (parts {c.parts})")
        base = self.bodies[choose_base([c.id for c in comps], self.fixed, {c.id: self.body_size(c) for c in comps})]
        self._base_in_place(base, poses)
        self._check_cancel()
        self.progress(k - 1, total, "estimate", f"step {k}: poses from {self.pose_source}")
        targets = self.targets_for(step, comps, base, poses)
        self.record.event("targets", step=k, base=base.id,
                          targets={cid: pose_to_json(T) for cid, T in targets.items()})
        # bottom up: a part whose slot lies above another's would block the way to it (the box's upper slats
        # over its lower ones); identical parts traded targets, so the graph's order does not say this
        movers = sorted((c for c in comps if c.id != base.id),
                        key=lambda c: round(self._lowest_point(c, targets[c.id]), 2))
        hold = getattr(self.port, "hold_base", None)
        if hold:
            hold(base, movers)  # the base stays put while parts are pushed into it (a clamp; in sim a joint)
        for c in movers:
            self._sane_target(c, targets[c.id], poses[base.id])
        for c in movers:
            target = targets[c.id]
            for attempt in (0, 1):
                self._check_cancel()
                arm, targets[c.id] = self._plan_transfer(k, total, c, base, target, poses)
                self.progress(k - 1, total, "pick", f"step {k}: {arm} picks {c.id}")
                try:
                    self.port.pick(arm, c)
                    break
                except StepFailure as e:
                    # the part slipped in the hand, or fell: it was set down (or lies where it fell); seen again
                    # and taken again, once
                    if e.reason != "grasp_slipped" or attempt:
                        raise
                    self.record.event("regrasp", step=k, body=c.id, arm=arm, reason=e.message)
                    now = self.port.locate(list(self.bodies.values()))
                    if c.id not in now:
                        raise StepFailure("part_dropped", f"{c.id} was not seen after it slipped") from e
                    poses.update(now)
            self._check_cancel()
            self.progress(k - 1, total, "place", f"step {k}: {arm} places {c.id}")
            self.port.place(arm, c, targets[c.id])
            # the insertion: a port that knows where the held part really is (the simulator's contact model, or an
            # operator on hardware) says whether it is in tolerance; fastening happens only then, at the target
            if getattr(self.port, "judges_insertion", False):
                self._fasten_judged(k, total, arm, c, base, targets[c.id], poses[base.id])
            else:
                self._place_measured(k, total, arm, c, base, targets[c.id])
        self.fixed.add(base.id)
        self.done.append(step.step_id)
        # its result with it: a crash between here and the step's end must not lose the step's design judgements
        self.results = [r for r in self.results if r.get("index") != step.index] + [self._done_result(step)]
        self._save()  # fastened is final: saved before anyone hears of it, so a crash now never redoes it
        self.progress(k, total, "verified", f"step {k} of {total} done")
