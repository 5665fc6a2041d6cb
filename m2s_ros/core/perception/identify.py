"""Identify part candidates against the job's bodies by registration, giving each body's T_world_body.

Per candidate cluster and shape class: hypotheses from the cluster's PCA frame (24 axis assignments) and, where
those do not explain the cluster (touching parts, odd partial views), from global FPFH + RANSAC; each refined by
point-to-plane ICP (scene -> model, robust kernel, so extra points of a touching part do not drag it) and scored by
render-and-compare: scene points explained by the posed model, minus pixels where the posed model would hide
surface that the camera actually sees behind it (free-space violations). The best accepted hypothesis over all
clusters is taken, its points removed, and the search repeats on what is left (several parts in one cluster), until
nothing acceptable remains. An accepted part takes its points from every cluster (a part cut in two by a nearer one
is two clusters), and what is left of a cluster is split into its connected pieces (legs standing on a seat, once
the seat is taken). Where a cluster is shorter than the model along one side (an end hidden behind a nearer part),
poses flush with either end are tried too; axis assignments are enumerated modulo the shape's symmetry, and feature
matching runs only where no top face already gives a pose the image confirms. Instances of equivalent bodies are
then assigned (Hungarian; nearest previous pose when there is one). What is left over is reported as unknown
objects; bodies never found are reported missing.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from m2s_ros.core.geometry import invert, pca_canonical_frame, pose_to_json, transform_points
from m2s_ros.core.perception.models import CUBE_ROTATIONS, SAMPLE_SPACING_M, BodyModel, build_models
from m2s_ros.core.perception.segment import (
    Candidate,
    SceneCloud,
    SegmentParams,
    candidates_from_segmentation,
    cluster,
    segment_scene,
)

log = logging.getLogger(__name__)


@dataclass
class IdentifyParams:
    voxel_coarse_m: float = 0.010
    voxel_fine_m: float = 0.004
    inlier_m: float = 0.007  # a scene point within this of the posed model is explained by it
    remove_m: float = 0.012  # points this close to an accepted part are consumed by it
    depth_tol_m: float = 0.012  # render-and-compare tolerance
    image_scale: int = 2  # render-and-compare at 1/scale resolution
    max_table_penetration_m: float = 0.015  # below the table top (z = 0) by more: impossible pose
    float_gap_m: tuple[float, float] = (0.004, 0.016)  # lowest point this far off the table (below the second
    # value: not resting on another part) makes a pose implausible ...
    float_penalty: float = 0.3  # ... costing up to this share of its score
    max_violation: float = 0.12  # reject a pose if this share of its projected pixels sees through it
    min_inliers: int = 80
    min_inlier_ratio: float = 0.25  # explained share of the candidate points near the model
    min_unknown_points: int = 150
    min_unknown_extent_m: float = 0.02
    max_rest_height_m: float = 0.15  # a candidate whose lowest point is higher is not resting on the table (a
    # gripper, an arm link, a held part): reported as unknown, not registered
    global_registration: str = "auto"  # "auto" (when PCA hypotheses fail), "always", "never"
    ransac_iterations: int = 20000
    max_hypotheses_fine: int = 2  # distinct coarse poses refined per (candidate, class)
    max_classes_fine: int = 2  # classes refined per candidate ...
    class_shortlist: float = 0.6  # ... unless their coarse score is this close to the best
    class_tie: float = 0.9  # classes this close to the best coarse score are always refined (a 0.402 m leg, a
    # 0.408 m and a 0.363 m stick look alike coarsely: the joint assignment needs each one's fine score)
    # a long part cut by nearer ones (a lying leg behind standing legs) is registered on one piece, free to slide
    # along its axis where its ends are hidden: slid by up to this share of its length against every piece ...
    slide_fraction: float = 0.3
    slide_step_m: float = 0.01
    slide_min_aspect: float = 2.5  # ... when its longest side is this many times its next
    seed: int = 0


@dataclass
class Observation:
    """What the camera gave: depth (metres, 0 = none, already filtered), intrinsics and pose."""

    depth: np.ndarray
    K: np.ndarray
    T_world_optical: np.ndarray

    @property
    def eye(self) -> np.ndarray:
        return self.T_world_optical[:3, 3]


@dataclass
class ClassModel:
    index: int
    rep: BodyModel
    tree: cKDTree  # dense canonical samples
    fine: Any  # open3d cloud with normals (canonical)
    coarse: Any
    coarse_fpfh: Any
    proj_points: np.ndarray  # canonical points used for projection
    proj_points_coarse: np.ndarray
    max_extent: float
    # axis assignments of the canonical frame that differ modulo the shape's symmetry (a square stick: 3 of 24)
    rotations: list[np.ndarray] = field(default_factory=lambda: list(CUBE_ROTATIONS))


@dataclass
class Hypothesis:
    T_world_canon: np.ndarray
    score: float = -np.inf
    n_inliers: int = 0
    inlier_mask: np.ndarray | None = None  # over the candidate's active points
    rmse: float = np.inf
    visible: int = 0
    violation: int = 0
    model_px: int = 0
    near_points: int = 0
    n_scored: int = 0  # scene points the score was computed over

    @property
    def violation_frac(self) -> float:
        return self.violation / max(self.model_px, 1)

    @property
    def visible_fraction(self) -> float:
        return self.visible / max(self.model_px, 1)

    @property
    def fitness(self) -> float:
        """Agreement of the posed model with the image where both see something: 1 = no contradiction."""
        return self.visible / max(self.visible + self.violation, 1)


@dataclass
class Detection:
    shape_class: int
    candidate: int
    hyp: Hypothesis
    pix: np.ndarray  # flat pixel indices of the explained points
    body: BodyModel | None = None
    T_world_body: np.ndarray | None = None
    label: int = 0


@dataclass
class UnknownObject:
    candidate: int
    points: np.ndarray
    pix: np.ndarray
    resting: bool = True  # False: off the table (an arm, a held part): not labelled in the scene image
    label: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "resting": self.resting,
            "centroid": [float(v) for v in self.points.mean(axis=0)],
            "extent": [float(v) for v in self.points.max(0) - self.points.min(0)],
            "n_points": int(len(self.points)),
        }


@dataclass
class SceneResult:
    """Everything one capture found; `to_json` gives the scene_parts payload (without the schema field)."""

    detections: list[Detection]
    unknown: list[UnknownObject]
    missing: list[dict[str, str]]
    mode: str
    seconds: float
    n_candidates: int
    image_shape: tuple[int, int]
    notes: list[str] = field(default_factory=list)

    def parts_json(self) -> list[dict[str, Any]]:
        out = []
        for d in self.detections:
            b = d.body
            assert b is not None and d.T_world_body is not None
            out.append({
                "id": b.id, "label": d.label, **({"name": b.name} if b.name else {}),
                "mesh": b.meshes[0], "meshes": list(b.meshes),
                "pose": pose_to_json(d.T_world_body),
                "fitness": round(float(d.hyp.fitness), 4),
                "visible_fraction": round(float(d.hyp.visible_fraction), 4),
                "inlier_rmse_mm": round(1e3 * float(d.hyp.rmse), 3) if np.isfinite(d.hyp.rmse) else 0.0,
                "n_points": int(d.hyp.n_inliers),
            })
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "frame": "world", "mode": self.mode, "parts": self.parts_json(),
            "unknown": [u.to_json() for u in self.unknown], "missing": list(self.missing),
            "n_candidates": self.n_candidates, "seconds": round(self.seconds, 4), "notes": list(self.notes),
        }

    def masks(self) -> list[tuple[int, np.ndarray, bool]]:
        """(label, boolean mask, is_part) per labelled thing, for the Set-of-Marks image."""
        h, w = self.image_shape
        out = []
        for d in self.detections:
            m = np.zeros(h * w, bool)
            m[d.pix] = True
            out.append((d.label, m.reshape(h, w), True))
        for u in self.unknown:
            if not u.resting:
                continue
            m = np.zeros(h * w, bool)
            m[u.pix] = True
            out.append((u.label, m.reshape(h, w), False))
        return out


@dataclass
class Located:
    """One known body looked for near where it should be (a part in the gripper): its pose, or why not."""

    T_world_body: np.ndarray | None
    shift_m: float = 0.0  # from the prior, at the body's centroid
    angle_rad: float = 0.0
    n_inliers: int = 0
    fitness: float = 0.0
    reason: str = ""
    shift_xyz_m: np.ndarray | None = None  # the same move as a world vector

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"found": self.T_world_body is not None, "shift_mm": round(1e3 * self.shift_m, 2),
                               "angle_deg": round(float(np.degrees(self.angle_rad)), 3), "n_points": self.n_inliers,
                               "fitness": round(self.fitness, 4)}
        if self.shift_xyz_m is not None:
            out["shift_xyz_mm"] = [round(1e3 * float(v), 2) for v in self.shift_xyz_m]
        if self.T_world_body is not None:
            out["pose"] = pose_to_json(self.T_world_body)
        if self.reason:
            out["reason"] = self.reason
        return out


# ---------------------------------------------------------------------------------------------------------------
def _o3d_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> Any:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    return pc


def _fpfh(pc: Any, voxel: float) -> Any:
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


def build_class_model(index: int, rep: BodyModel, params: IdentifyParams) -> ClassModel:
    rng = np.random.default_rng(params.seed)

    def thin(spacing: float) -> Any:
        # a random subset keeps true face normals (voxel averaging would cancel them on thin boards and edges)
        n = min(len(rep.canon_points), max(50, int(rep.area / spacing**2)))
        ix = rng.choice(len(rep.canon_points), n, replace=False)
        return _o3d_cloud(rep.canon_points[ix], rep.canon_normals[ix])

    fine = thin(params.voxel_fine_m)
    coarse = thin(params.voxel_coarse_m)
    proj = rep.canon_points
    proj_c = np.asarray(coarse.points)
    if len(proj) > 40000:
        proj = proj[rng.choice(len(proj), 40000, replace=False)]
    return ClassModel(index, rep, cKDTree(rep.canon_points), fine, coarse, _fpfh(coarse, params.voxel_coarse_m),
                      proj, proj_c, float(np.max(rep.extents)), _distinct_rotations(rep.symmetry.rotations))


def _distinct_rotations(symmetries: list[np.ndarray]) -> list[np.ndarray]:
    """CUBE_ROTATIONS up to the shape's symmetries: R and R @ S pose the model the same way."""
    out: list[np.ndarray] = []
    for R in CUBE_ROTATIONS:
        if not any(np.allclose(R, K @ S, atol=1e-3) for K in out for S in symmetries):
            out.append(R)
    return out




class Identifier:
    """Stateless per call apart from cached class models (bodies are rebuilt only when the request changes)."""

    def __init__(self, params: IdentifyParams | None = None, segment_params: SegmentParams | None = None):
        self.params = params or IdentifyParams()
        self.segment_params = segment_params or SegmentParams()
        self._key: tuple | None = None
        self.bodies: list[BodyModel] = []
        self.classes: list[ClassModel] = []
        self.load_failures: list[dict[str, str]] = []
        self._expected: dict[str, np.ndarray] = {}
        self._plates: list[tuple[np.ndarray, np.ndarray, float]] | None = None  # fixture plates, from segment_params

    # -- models ---------------------------------------------------------------------------------------------
    def set_bodies(self, specs: list[dict[str, Any]], base_dir: str | None = None) -> None:
        import json

        key = (json.dumps(specs, sort_keys=True), base_dir)
        if key == self._key:
            return
        self.bodies, reps, self.load_failures = build_models(specs, base_dir)
        self.classes = [build_class_model(ci, self.bodies[r], self.params) for ci, r in enumerate(reps)]
        self._key = key
        log.info("perception models: %d bodies in %d shape classes", len(self.bodies), len(self.classes))

    # -- the whole pipeline ---------------------------------------------------------------------------------
    def detect(self, depth: np.ndarray, K: np.ndarray, T_world_optical: np.ndarray,
               prior: dict[str, np.ndarray] | None = None, segmentation: np.ndarray | None = None,
               expected: dict[str, np.ndarray] | None = None) -> SceneResult:
        """Identify and localise the bodies set with `set_bodies` in one depth image.

        `expected` (T_world_body per body id) adds a pose hypothesis where the caller last saw or put a body: a
        subassembly with two legs standing in adjacent corners gives its principal axes and top faces nothing to
        start from, and one of its standing legs was taken for a free leg standing there.

        `segmentation` switches to the ORACLE mode (evaluation only): candidates come from the simulator's
        segmentation image instead of table removal and clustering; identification is unchanged.
        """
        t0 = time.perf_counter()
        notes: list[str] = []
        candidates, fg, d = segment_scene(depth, K, T_world_optical, self.segment_params)
        mode = "registration"
        if segmentation is not None:
            mode = "oracle_segmentation"
            candidates = [c for _sid, c in candidates_from_segmentation(fg, segmentation)]
            notes.append("ORACLE: candidates from the simulator's segmentation (evaluation only)")
        obs = Observation(d, K, T_world_optical)
        self._expected = expected or {}
        dets, unknown = self._identify(candidates, fg.shape, obs)
        self._assign_instances(dets, prior or {})
        if self.segment_params.fixture_slots:
            self._snap_to_slots(dets, fg)
        found = {d.body.id for d in dets if d.body is not None}
        missing = [{"id": b.id, **({"name": b.name} if b.name else {}), "reason": "not found in view"}
                   for b in self.bodies if b.id not in found]
        missing += [{"id": f["id"], "reason": f["reason"]} for f in self.load_failures]
        if not candidates:
            notes.append("nothing above the table")
        self._label(dets, unknown, fg.shape)
        return SceneResult(dets, unknown, missing, mode, time.perf_counter() - t0, len(candidates),
                           fg.shape, notes)

    def locate(self, depth: np.ndarray, K: np.ndarray, T_world_optical: np.ndarray, body_id: str,
               T_prior: np.ndarray, max_shift_m: float = 0.03) -> Located:
        """Body `body_id` (one of `set_bodies`) near `T_prior` (T_world_body): robust ICP from the prior against
        the depth points around it, kept when the image confirms it (enough points explained, little seen through).

        For a part in the gripper: the grasp moved it, or perception had it a few mm off, and the place that
        follows needs where it really sits in the hand. The gripper's fingers beside it are the ICP's outliers."""
        p = self.params
        body = next((b for b in self.bodies if b.id == body_id), None)
        if body is None:
            raise KeyError(body_id)
        cm = self.classes[body.shape_class]
        T0 = _repcanon_pose(T_prior, body)
        _c, fg, d = segment_scene(depth, K, T_world_optical, self.segment_params)
        obs = Observation(d, K, T_world_optical)
        lo, hi = _world_bounds(cm, T0, max_shift_m)
        pts = fg.points[np.all((fg.points >= lo) & (fg.points <= hi), axis=1)]
        if len(pts):
            pts = pts[_surface_distance(cm, transform_points(invert(T0), pts)) < max_shift_m]
        if len(pts) < p.min_inliers:
            return Located(None, n_inliers=len(pts), reason=f"{len(pts)} points near the expected pose")
        cloud = _o3d_cloud(pts).voxel_down_sample(p.voxel_fine_m)
        T = _icp(cloud, cm.fine, T0, [0.5 * max_shift_m, 3 * p.voxel_fine_m, 1.5 * p.voxel_fine_m], [20, 15, 15])
        T = _fit_ends(cm, pts, T, p.inlier_m, p.slide_min_aspect)
        h = self._score(cm, pts, T, obs, cm.proj_points, p.image_scale)
        T_body = _body_pose(T, body)
        c0, c1 = transform_points(T_prior, body.centroid[None])[0], transform_points(T_body, body.centroid[None])[0]
        shift = float(np.linalg.norm(c1 - c0))
        dR = T_prior[:3, :3].T @ T_body[:3, :3]
        angle = float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        out = Located(T_body, shift, angle, h.n_inliers, float(h.fitness), shift_xyz_m=c1 - c0)
        if not np.isfinite(h.score) or h.n_inliers < p.min_inliers:
            out.T_world_body, out.reason = None, f"{h.n_inliers} points explained (fewer than {p.min_inliers})"
        elif h.violation_frac > p.max_violation:
            out.T_world_body, out.reason = None, f"{100 * h.violation_frac:.0f} % of it seen through"
        elif shift > max_shift_m:
            out.T_world_body, out.reason = None, f"{1e3 * shift:.1f} mm from the expected pose"
        return out

    def compare(self, depth: np.ndarray, K: np.ndarray, T_world_optical: np.ndarray, body_id: str,
                poses: list[np.ndarray]) -> list[dict[str, Any]]:
        """How well body `body_id` at each of `poses` (T_world_body) explains one depth image, with no fitting: the
        detector's render-and-compare score, the scene points it explains and the share of it seen through. A test
        of hypotheses (is the part where the world fastened it, or where a detection slid it?)."""
        body = next((b for b in self.bodies if b.id == body_id), None)
        if body is None:
            raise KeyError(body_id)
        cm = self.classes[body.shape_class]
        _c, fg, d = segment_scene(depth, K, T_world_optical, self.segment_params)
        obs = Observation(d, K, T_world_optical)
        out = []
        for T in poses:
            h = self._score(cm, fg.points, _repcanon_pose(T, body), obs, cm.proj_points, self.params.image_scale)
            out.append({"score": float(h.score) if np.isfinite(h.score) else -1e9, "n_points": int(h.n_inliers),
                        "fitness": round(float(h.fitness), 4), "seen_through": round(float(h.violation_frac), 4)})
        return out

    def _snap_to_slots(self, dets: list[Detection], fg: SceneCloud) -> None:
        """A board registered standing in a rack slot takes the pose the slot holds it in (fixtures.py)."""
        from m2s_ros.core.perception.fixtures import snap_to_slot

        for d in dets:
            if d.body is None or d.T_world_body is None:
                continue
            idx = np.searchsorted(fg.pix, d.pix)
            seen = fg.points[np.clip(idx, 0, max(len(fg.pix) - 1, 0))] if len(fg.pix) else np.zeros((0, 3))
            T = snap_to_slot(d.T_world_body, d.body.points, seen, self.segment_params.fixture_slots)
            if T is not None:
                d.T_world_body = T

    # -- identification -------------------------------------------------------------------------------------
    def _identify(self, candidates: list[Candidate], shape: tuple[int, int], obs: Observation
                  ) -> tuple[list[Detection], list[UnknownObject]]:
        p = self.params
        candidates = list(candidates)  # pieces of split clusters are appended
        remaining = {c.index: 0 for c in self.classes}
        for b in self.bodies:
            remaining[b.shape_class] += 1
        floating = {c.index for c in candidates if np.percentile(c.points[:, 2], 1) > p.max_rest_height_m}
        active = {c.index: np.full(len(c.points), c.index not in floating) for c in candidates}
        by_index = {c.index: c for c in candidates}
        coarse: dict[tuple[int, int], list[Hypothesis]] = {}
        fine: dict[tuple[int, int], Hypothesis | None] = {}
        global_done: set[int] = set()
        dets: list[Detection] = []
        while True:
            options: list[tuple[float, int, int, Hypothesis]] = []
            for c in candidates:
                m = active[c.index]
                if m.sum() < p.min_inliers:
                    continue
                live = [cm for cm in self.classes if remaining[cm.index] > 0]
                for cm in live:
                    if (c.index, cm.index) not in coarse:
                        hs = self._coarse_register(cm, c.points[m], obs) + self._expected_hyps(cm, c.points[m], obs)
                        coarse[(c.index, cm.index)] = sorted(hs, key=lambda h: -h.score)
                # global registration only where no class explains the cluster from its principal axes: touching
                # parts, unusual resting poses (it is the slow part, and useless for the wrong classes); and, as a
                # second pass, where a class seemed to explain it coarsely but no fine pose was accepted (a lying
                # leg's coarse pose in a stick's cloud with a few stray points: the top faces give the stick)
                for second in (False, True):
                    ratio = max((h.n_inliers / max(h.n_scored, 1) for cm in live for h in coarse[(c.index, cm.index)]
                                 if h.violation_frac <= p.max_violation), default=0.0)
                    want_global = p.global_registration == "always" or (p.global_registration == "auto"
                                                                             and (ratio < 0.8 or second))
                    if want_global and c.index not in global_done:
                        global_done.add(c.index)
                        for key in [kk for kk in fine if kk[0] == c.index]:
                            del fine[key]  # new coarse poses: refine again
                        cloud = self._scene_cloud(c.points[m], obs)
                        patches = _top_patches(np.asarray(cloud.points), p.voxel_coarse_m)
                        for cm in live:
                            hs = coarse[(c.index, cm.index)] + self._patch_hyps(cm, cloud, patches, obs)
                            coarse[(c.index, cm.index)] = sorted(hs, key=lambda h: -h.score)
                        # feature matching (the slowest step) only where no top face gives a pose that the image
                        # confirms; once that part is taken, what is left of the cluster gets its own chance
                        if p.global_registration == "always" or not any(
                                self._convincing(h) for cm in live for h in coarse[(c.index, cm.index)][:2]):
                            scene_f = (cloud, _fpfh(cloud, p.voxel_coarse_m))
                            for cm in live:
                                hs = coarse[(c.index, cm.index)] + self._global_hyps(cm, scene_f, obs)
                                coarse[(c.index, cm.index)] = sorted(hs, key=lambda h: -h.score)
                    # refine only the classes whose coarse fit competes; fall back down the list if they are rejected
                    ranked = sorted((cm for cm in live if coarse[(c.index, cm.index)]),
                                    key=lambda cm: -coarse[(c.index, cm.index)][0].score)
                    if not ranked:
                        break
                    top = coarse[(c.index, ranked[0].index)][0].score
                    accepted = 0
                    for n, cm in enumerate(ranked):
                        key = (c.index, cm.index)
                        tie = top > 0 and coarse[key][0].score >= p.class_tie * top
                        if n >= p.max_classes_fine and (accepted or n >= 2 * p.max_classes_fine) and not tie:
                            break
                        if accepted and coarse[key][0].score < p.class_shortlist * top:
                            break
                        if key not in fine:
                            fine[key] = self._refine(cm, c.points[m], coarse[key], obs)
                        h = fine[key]
                        if h is None:
                            continue
                        accepted += 1
                        options.append((h.score, c.index, cm.index, h))
                    if accepted or c.index in global_done or p.global_registration != "auto":
                        break
            best = _joint_pick(options, remaining)
            if best is None:
                break
            _, ci, k, h = best
            cm_k = self.classes[k]
            h = self._slide(cm_k, ci, h, candidates, active, floating, obs)
            # the part's points in every cluster: a part cut in two by a nearer one (a lying leg behind a standing
            # one) is two clusters, and its far piece must not stay behind as an unknown object
            lo, hi = _world_bounds(cm_k, h.T_world_canon, p.remove_m)
            pix: list[np.ndarray] = []
            touched: list[int] = []
            for c in candidates:
                idx = np.flatnonzero(active[c.index])
                if not len(idx):
                    continue
                pts = c.points[idx]
                if c.index != ci and (np.any(pts.min(0) > hi) or np.any(pts.max(0) < lo)):
                    continue
                dist = _surface_distance(cm_k, transform_points(invert(h.T_world_canon), pts))
                consumed = idx[dist < p.remove_m]
                if c.index != ci and len(consumed) < 10:
                    continue
                pix.append(c.pix[idx[dist < p.inlier_m]])
                active[c.index][consumed] = False
                touched.append(c.index)
            dets.append(Detection(k, ci, h, np.concatenate(pix)))
            remaining[k] -= 1
            for t in touched:
                # what is left of a cluster falls apart into its connected pieces (two legs standing on a seat
                # once the seat is taken): each piece is registered on its own
                pieces = self._split(by_index[t], active[t], shape, len(by_index))
                if pieces:
                    active[t][:] = False
                    for piece in pieces:
                        candidates.append(piece)
                        by_index[piece.index] = piece
                        active[piece.index] = np.ones(len(piece.points), bool)
                for cache in (coarse, fine):
                    for key in [kk for kk in cache if kk[0] == t]:
                        del cache[key]
                global_done.discard(t)
        unknown: list[UnknownObject] = []
        for c in candidates:
            if c.index in floating:
                unknown.append(UnknownObject(c.index, c.points, c.pix, resting=False))
                continue
            m = active[c.index]
            if m.sum() < p.min_unknown_points:
                continue
            sub = SceneCloud(c.points[m], c.pix[m], shape)
            sp = SegmentParams(**{**self.segment_params.__dict__, "min_cluster_points": p.min_unknown_points})
            for part in cluster(sub, sp):
                if np.max(part.extent()) >= p.min_unknown_extent_m:
                    unknown.append(UnknownObject(c.index, part.points, part.pix))
        return dets, unknown

    def _slide(self, cm: ClassModel, ci: int, h: Hypothesis, candidates: list[Candidate],
               active: dict[int, np.ndarray], floating: set[int], obs: Observation) -> Hypothesis:
        """The accepted pose of a long part slid along its long axis to where it explains the most of every
        resting cluster's free points (its other pieces too), then refined; unchanged unless that scores better.

        One piece of a part cut in three leaves the part's position along its axis to the free-space test alone,
        and that is silent where a nearer part hides the ends: the main job's leg behind two standing legs was
        registered 44 mm along its axis from where it lay, its far piece left over as an unknown object."""
        p = self.params
        ext = np.ptp(cm.rep.canon_points, axis=0)
        axes = np.argsort(ext)[::-1]
        if ext[axes[0]] < p.slide_min_aspect * ext[axes[1]]:
            return h
        reach = p.slide_fraction * ext[axes[0]]
        lo_c, hi_c = cm.rep.canon_points.min(0), cm.rep.canon_points.max(0)
        a = axes[0]
        side = np.delete(np.arange(3), a)
        to_canon = invert(h.T_world_canon)
        own = next(c for c in candidates if c.index == ci).points[active[ci]]
        beyond = 0  # free points in the corridor past either end: a slide can only matter with some there
        others = []
        for c in candidates:
            if c.index == ci or c.index in floating or not active[c.index].any():
                continue
            q = transform_points(to_canon, c.points[active[c.index]])
            inside = np.all((q[:, side] > lo_c[side] - p.remove_m) & (q[:, side] < hi_c[side] + p.remove_m), axis=1)
            inside &= (q[:, a] > lo_c[a] - reach) & (q[:, a] < hi_c[a] + reach)
            beyond += int(np.sum(inside & ((q[:, a] < lo_c[a] - p.remove_m) | (q[:, a] > hi_c[a] + p.remove_m))))
            others.append(c.points[active[c.index]][inside])
        if beyond < p.min_inliers // 2:
            return h
        pts = np.concatenate([own] + others)
        base = self._score(cm, pts, h.T_world_canon, obs, cm.proj_points, p.image_scale)
        out = self._along_axis(cm, pts, h.T_world_canon, obs, reach)
        if out is None or out.score <= base.score + p.min_inliers or out.violation_frac > p.max_violation:
            return h
        return out

    def _along_axis(self, cm: ClassModel, pts: np.ndarray, T0: np.ndarray, obs: Observation, reach: float
                    ) -> Hypothesis | None:
        """The pose slid along the model's longest axis (within +-reach) to its best coarse score, refined and
        scored in full; None when no slide beats T0. Point-to-plane ICP hardly feels a stick's axis (only its small
        end faces do); the render-and-compare score does (an end past the real one is seen through)."""
        p = self.params
        a = int(np.argmax(np.ptp(cm.rep.canon_points, axis=0)))
        coarse = np.asarray(_o3d_cloud(pts).voxel_down_sample(p.voxel_coarse_m).points)

        def coarse_score(T: np.ndarray) -> float:
            return self._score(cm, coarse, T, obs, cm.proj_points_coarse, 4 * p.image_scale,
                               point_area=p.voxel_coarse_m ** 2, inlier_m=p.voxel_coarse_m).score

        axis = T0[:3, a]
        best_T, best_s = T0, coarse_score(T0)
        for off in np.arange(-reach, reach + 1e-9, p.slide_step_m):
            T = T0.copy()
            T[:3, 3] += off * axis
            sc = coarse_score(T)
            if sc > best_s:
                best_T, best_s = T, sc
        if best_T is T0:
            return None
        best = self._score(cm, pts, best_T, obs, cm.proj_points, p.image_scale)
        fine = _o3d_cloud(pts).voxel_down_sample(p.voxel_fine_m)
        T = _icp(fine, cm.fine, best_T, [3 * p.voxel_fine_m, 1.5 * p.voxel_fine_m], [15, 15])
        out = self._score(cm, pts, T, obs, cm.proj_points, p.image_scale)
        return out if out.score > best.score else best

    def _split(self, c: Candidate, mask: np.ndarray, shape: tuple[int, int], first_index: int) -> list[Candidate]:
        """The active points of a cluster as new candidates when they form several pieces (else [])."""
        if mask.sum() < self.params.min_inliers:
            return []
        pieces = cluster(SceneCloud(c.points[mask], c.pix[mask], shape), self.segment_params)
        if len(pieces) < 2:
            return []
        for n, piece in enumerate(pieces):
            piece.index = first_index + n
        return pieces

    def _coarse_register(self, cm: ClassModel, pts: np.ndarray, obs: Observation) -> list[Hypothesis]:
        """Coarse poses of class `cm` in these scene points, best first (PCA axis assignments, FPFH + RANSAC)."""
        p = self.params
        coarse = _o3d_cloud(pts).voxel_down_sample(p.voxel_coarse_m)
        cp = np.asarray(coarse.points)
        if len(cp) < 10:
            return []
        # a cluster fits in a model of its size, or contains it (touching parts); far smaller: not this class
        if np.linalg.norm(cp.max(0) - cp.min(0)) < 0.25 * cm.max_extent:
            return []
        # ... nor far lower than the model lies in any pose (its top would show above everything in the cluster)
        z_top = float(cp[:, 2].max())
        if z_top < 0.5 * float(np.min(cm.rep.extents)) - 0.01:
            return []
        # parts rest on the table: first try the cluster's horizontal principal axes with z up, then its full PCA
        # frame (tilted parts); each with every axis assignment the cluster's extents allow
        scored: list[Hypothesis] = []
        for frame in (_horizontal_frame, pca_canonical_frame):
            T_ws = frame(cp)
            local = transform_points(invert(T_ws), cp)
            # robust box: a few stray points at a depth edge must not make a part look too wide for itself
            l_lo, l_hi = np.percentile(local, 1, axis=0), np.percentile(local, 99, axis=0)
            e_s = l_hi - l_lo
            e_m = cm.rep.extents
            for R in cm.rotations:
                i, j = np.nonzero(R)  # canonical axis j lies along scene axis i
                if np.all(e_s[i] <= 1.15 * e_m[j] + 0.015):
                    if frame is not _horizontal_frame:
                        scored.append(self._coarse(cm, coarse, T_ws @ _rot4(R), obs))
                        continue
                    if z_top < 0.5 * e_m[j[i == 2][0]] - 0.01:
                        continue  # standing this way it would rise far above the cluster
                    # resting on the table: centre half the vertical extent up, xy at the cluster's box centre
                    # (a centroid of the visible side would start ICP on the wrong face); where the model is
                    # longer than the cluster (an end hidden behind a nearer part), also flush with either end
                    # of it: render-and-compare tells which end is hidden and which would show empty table
                    offsets = []
                    for ax in (0, 1):
                        m_len, o_len = e_m[j[i == ax][0]], e_m[j[i == 1 - ax][0]]
                        mid = (l_hi[ax] + l_lo[ax]) / 2
                        offs = [mid]
                        # cut short along this axis only (the other one fits): a leg behind a nearer part
                        if m_len > e_s[ax] + 0.02 and e_s[1 - ax] > 0.7 * o_len - 0.01:
                            offs += [l_lo[ax] + m_len / 2, l_hi[ax] - m_len / 2]
                        offsets.append(offs)
                    for ox in offsets[0]:
                        for oy in offsets[1]:
                            T0 = T_ws @ _rot4(R)
                            T0[:2, 3] = T_ws[:2, :2] @ np.array([ox, oy]) + T_ws[:2, 3]
                            T0[2, 3] = e_m[j[i == 2][0]] / 2
                            scored.append(self._coarse(cm, coarse, T0, obs))
            best_ratio = max((s.n_inliers / len(cp) for s in scored if s.violation_frac <= p.max_violation),
                             default=0.0)
            if best_ratio >= 0.9:
                break
        scored.sort(key=lambda s: -s.score)
        return scored

    def _expected_hyps(self, cm: ClassModel, pts: np.ndarray, obs: Observation) -> list[Hypothesis]:
        """Coarse poses of class `cm` where an expected body of it should be, if these points reach there."""
        out = []
        coarse = None
        for b in self.bodies:
            T = self._expected.get(b.id)
            if T is None or b.shape_class != cm.index:
                continue
            T0 = _repcanon_pose(T, b)
            lo, hi = _world_bounds(cm, T0, self.params.remove_m)
            near = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
            if len(near) < self.params.min_inliers:
                continue
            if coarse is None:
                coarse = _o3d_cloud(pts).voxel_down_sample(self.params.voxel_coarse_m)
            out.append(self._coarse(cm, coarse, T0, obs))
        return out

    def _scene_cloud(self, pts: np.ndarray, obs: Observation) -> Any:
        """Coarse scene cloud with normals towards the camera (for features and top faces)."""
        import open3d as o3d

        v = self.params.voxel_coarse_m
        coarse = _o3d_cloud(pts).voxel_down_sample(v)
        coarse.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * v, max_nn=30))
        coarse.orient_normals_towards_camera_location(obs.eye)
        return coarse

    def _convincing(self, h: Hypothesis) -> bool:
        """A coarse pose the image confirms: most of the posed model seen where it should be, none seen through."""
        return (np.isfinite(h.score) and h.n_inliers >= self.params.min_inliers
                and h.violation_frac <= 0.5 * self.params.max_violation and h.visible_fraction >= 0.75)

    def _patch_hyps(self, cm: ClassModel, coarse: Any, patches: list[tuple[np.ndarray, float, float]],
                    obs: Observation) -> list[Hypothesis]:
        """Poses resting on the table whose top face is one of the cluster's horizontal patches: at the patch's
        centre, or at its corners when the patch is larger than the model (parts touching at the same height)."""
        e_m = cm.rep.extents
        out = []
        for T_p, W, H in patches:
            z_top = T_p[2, 3]
            for R in cm.rotations:
                i, j = np.nonzero(R)
                jv = int(j[i == 2][0])
                if abs(e_m[jv] - z_top) > max(0.012, 0.15 * e_m[jv]):
                    continue  # the top face is not at this part's height in this orientation
                ex, ey = e_m[int(j[i == 0][0])], e_m[int(j[i == 1][0])]
                if ex > W + 0.6 * ex + 0.05 or ey > H + 0.6 * ey + 0.05:
                    continue  # far larger than the patch (a patch may be partly hidden, not mostly)
                ox = [0.0] if W <= ex + 0.01 else [-(W - ex) / 2, (W - ex) / 2]
                oy = [0.0] if H <= ey + 0.01 else [-(H - ey) / 2, (H - ey) / 2]
                # a patch cut short along one side only (an end hidden behind a nearer part): also flush with
                # either end of it
                if ex > W + 0.02 and H > 0.7 * ey - 0.01:
                    ox += [-(ex - W) / 2, (ex - W) / 2]
                if ey > H + 0.02 and W > 0.7 * ex - 0.01:
                    oy += [-(ey - H) / 2, (ey - H) / 2]
                for dx in ox:
                    for dy in oy:
                        T0 = T_p @ _rot4(R)
                        T0[:3, 3] = T_p[:3, 3] + dx * T_p[:3, 0] + dy * T_p[:3, 1]
                        T0[2, 3] = e_m[jv] / 2
                        out.append(self._coarse(cm, coarse, T0, obs))
        return out

    def _global_hyps(self, cm: ClassModel, scene_f: tuple[Any, Any], obs: Observation) -> list[Hypothesis]:
        """FPFH feature matching + RANSAC (scene -> canonical model), then the coarse ICP and score."""
        import open3d as o3d

        p = self.params
        reg = o3d.pipelines.registration
        coarse, f = scene_f
        if len(coarse.points) < 10:
            return []
        v = p.voxel_coarse_m
        o3d.utility.random.seed(p.seed)
        res = reg.registration_ransac_based_on_feature_matching(
            coarse, cm.coarse, f, cm.coarse_fpfh, False, 1.5 * v,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
            reg.RANSACConvergenceCriteria(p.ransac_iterations, 0.999),
        )
        if res.fitness <= 0:
            return []
        return [self._coarse(cm, coarse, invert(np.asarray(res.transformation)), obs)]

    def _refine(self, cm: ClassModel, pts: np.ndarray, scored: list[Hypothesis], obs: Observation
                ) -> Hypothesis | None:
        """Fine ICP of the best distinct coarse poses; the best one if it passes the acceptance tests."""
        p = self.params
        fine = _o3d_cloud(pts).voxel_down_sample(p.voxel_fine_m)
        out: Hypothesis | None = None
        tried: list[np.ndarray] = []
        for s in scored:
            if len(tried) >= p.max_hypotheses_fine:
                break
            if any(_close(s.T_world_canon, T) for T in tried):
                continue
            tried.append(s.T_world_canon)
            T = _icp(fine, cm.fine, s.T_world_canon, [3 * p.voxel_fine_m, 1.5 * p.voxel_fine_m], [15, 15])
            h = self._score(cm, pts, T, obs, cm.proj_points, p.image_scale)
            if out is None or h.score > out.score:
                out = h
        if out is None:
            return None
        if (not np.isfinite(out.score) or out.violation_frac > p.max_violation or out.n_inliers < p.min_inliers
                or out.n_inliers < p.min_inlier_ratio * max(out.near_points, 1)):
            return None
        return out

    def _coarse(self, cm: ClassModel, coarse: Any, T0: np.ndarray, obs: Observation) -> Hypothesis:
        T = _icp(coarse, cm.coarse, T0, [2.5 * self.params.voxel_coarse_m], [12], point_to_plane=True)
        return self._score(cm, np.asarray(coarse.points), T, obs, cm.proj_points_coarse, 4 * self.params.image_scale,
                           point_area=self.params.voxel_coarse_m ** 2, inlier_m=self.params.voxel_coarse_m)

    def _score(self, cm: ClassModel, pts: np.ndarray, T_world_canon: np.ndarray, obs: Observation,
               model_points: np.ndarray, scale: int, point_area: float | None = None,
               inlier_m: float | None = None) -> Hypothesis:
        """Render-and-compare score; `point_area` is the surface one scene point stands for (None: a pixel's)."""
        p = self.params
        q = transform_points(invert(T_world_canon), pts)
        tau = inlier_m or p.inlier_m
        dist = _surface_distance(cm, q)
        inl = dist < tau
        n_inl = int(inl.sum())
        near = int((dist < 0.03).sum())
        rmse = float(np.sqrt(np.mean(dist[inl] ** 2))) if n_inl else 0.0
        # soft inlier count: a model that is a few mm off everywhere (a thinner stick in a thicker one's cloud)
        # explains the points less well than the right one, though both are "within tolerance"
        soft = float(np.sum(np.clip(1.0 - (dist / tau) ** 2, 0.0, None)))
        model_world = transform_points(T_world_canon, model_points)
        if np.mean(model_world[:, 2] < -p.max_table_penetration_m) > 0.01:
            # a part cannot sink into the table (a block's top face fitted to a board would hide the rest below it)
            return Hypothesis(T_world_canon, -np.inf, n_inl, inl, rmse, 0, 0, 0, near, len(pts))
        vis, viol, occ, tot, zmed = _render_compare(obs, model_world, scale, p.depth_tol_m)
        # a free-space violation costs twice the scene points its pixel's surface would hold
        pixel_area = (zmed * scale / obs.K[0, 0]) ** 2
        per_point = point_area if point_area is not None else (zmed / obs.K[0, 0]) ** 2
        score = soft - 2.0 * viol * pixel_area / max(per_point, 1e-12)
        # a part rests on the table or on something at least a board thick: its lowest point a few mm above the
        # table (a thin stick floating in a thicker leg's cloud) or below it (the leg sunk into a stick's cloud)
        # is a pose no part takes, though each fits the visible surfaces within the tolerance
        z_low = float(model_world[:, 2].min())
        # measured from what it stands on: a board in a rack stands on its plate, 1 cm up (taken for floating, a
        # box's end panel lost its rack to the box's bottom board, which then lost its own cluster to the panel)
        z_low -= self._support(model_world[model_world[:, 2] < z_low + 0.002])
        if z_low < p.float_gap_m[1]:
            bad = float(np.clip((abs(z_low) - p.float_gap_m[0]) / p.float_gap_m[0], 0.0, 1.0))
            score -= p.float_penalty * bad * soft
        return Hypothesis(T_world_canon, score, n_inl, inl, rmse, vis, viol, tot, near, len(pts))

    def _support(self, low_points: np.ndarray) -> float:
        """Height of the fixture top (a rack's plate) under most of these points; 0 (the table) when none."""
        if self._plates is None:  # once: this runs for every scored hypothesis
            tops = [(invert(T), np.asarray(ext[:2]) / 2, float(T[2, 3] + ext[2] / 2))
                    for T, ext in self.segment_params.exclude_boxes]
            self._plates = [t for t in tops if 0.0 < t[2] < 0.05]  # a plate above the table, not a fin or a stop
        best = 0.0
        for T_inv, half, top in self._plates:
            local = transform_points(T_inv, low_points)
            if top > best and np.mean(np.all(np.abs(local[:, :2]) <= half, axis=1)) > 0.5:
                best = top
        return best

    # -- instances and labels -------------------------------------------------------------------------------
    def _assign_instances(self, dets: list[Detection], prior: dict[str, np.ndarray]) -> None:
        for cm in self.classes:
            ds = [d for d in dets if d.shape_class == cm.index]
            bs = [b for b in self.bodies if b.shape_class == cm.index]
            if not ds:
                continue
            T_bodies = [[_body_pose(d.hyp.T_world_canon, b) for b in bs] for d in ds]
            cost = np.zeros((len(ds), len(bs)))
            for i, d in enumerate(ds):
                for j, b in enumerate(bs):
                    # fitness is equal across identical bodies: keep a body where it was seen last, else in order
                    if b.id in prior:
                        c_now = transform_points(T_bodies[i][j], b.centroid[None])[0]
                        c_then = transform_points(prior[b.id], b.centroid[None])[0]
                        cost[i, j] = float(np.linalg.norm(c_now - c_then))
                    else:
                        cost[i, j] = 1e-3 * (i + j) if len(prior) else 1e-6 * abs(i - j)
                    cost[i, j] -= d.hyp.fitness
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols):
                ds[i].body = bs[j]
                ds[i].T_world_body = T_bodies[i][j]

    @staticmethod
    def _label(dets: list[Detection], unknown: list[UnknownObject], shape: tuple[int, int]) -> None:
        """Numbers 1..n on parts in reading order of the image (bands of 1/6 of its height, left to right)."""
        h, w = shape

        def key(pix: np.ndarray) -> tuple[float, float]:
            v, u = np.divmod(pix, w)
            return (float(np.median(v)) // (h / 6), float(np.median(u)))

        ordered = sorted(dets, key=lambda d: key(d.pix) if len(d.pix) else (1e9, 1e9))
        for i, d in enumerate(ordered):
            d.label = i + 1
        dets.sort(key=lambda d: d.label)
        for j, u in enumerate(unknown):
            u.label = len(dets) + j + 1


def _joint_pick(options: list[tuple[float, int, int, Hypothesis]], remaining: dict[int, int]
                ) -> tuple[float, int, int, Hypothesis] | None:
    """The next part to accept: the best-scoring pair of the assignment of candidates to the remaining class
    instances that maximises the total score, not simply the best pair.

    Greedy choice goes wrong where classes look alike: a thin 0.408 m stick fitted (floating a little) into a lying
    0.402 m leg's cloud may score a few points above the leg itself, and taking it leaves the real stick to the
    0.363 m stick class and that class's last instance missing. Jointly, leg-in-leg plus stick-in-stick explains
    more of the scene. One part per candidate per round: parts of a multi-part cluster follow in later rounds.
    """
    if not options:
        return None
    rows = sorted({o[1] for o in options})
    cols = [k for k in sorted({o[2] for o in options}) for _ in range(max(remaining.get(k, 0), 0))]
    if not cols:
        return None
    r_ix = {ci: n for n, ci in enumerate(rows)}
    W = np.zeros((len(rows), len(cols)))
    pick: dict[tuple[int, int], tuple[float, int, int, Hypothesis]] = {}
    for o in options:
        key = (o[1], o[2])
        if key not in pick or o[0] > pick[key][0]:
            pick[key] = o
    for (ci, k), o in pick.items():
        # accepted hypotheses only; a tiny floor keeps a (rare) negative score a possible choice over none
        w = max(float(o[0]), 1e-3)
        for n, kk in enumerate(cols):
            if kk == k:
                W[r_ix[ci], n] = w
    rr, cc = linear_sum_assignment(W, maximize=True)
    chosen = [pick[(rows[a], cols[b])] for a, b in zip(rr, cc) if W[a, b] > 0]
    if not chosen:
        return max(options, key=lambda o: o[0])
    return max(chosen, key=lambda o: o[0])


def _top_patches(points: np.ndarray, voxel: float, band_m: float = 0.006, min_points: int = 12
                 ) -> list[tuple[np.ndarray, float, float]]:
    """Horizontal top faces in a cluster: (frame at the patch centre and height, x along its long side; long
    side; short side), from the peaks of the height histogram and the xy connected parts of each band."""
    import cv2
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree as Tree

    z = points[:, 2]
    if len(z) < min_points:
        return []
    bins = np.arange(0.0, float(z.max()) + 2 * band_m, band_m / 2)
    hist, edges = np.histogram(z, bins=bins)
    out = []
    for k in range(len(hist)):
        lo, hi = hist[k - 1] if k else 0, hist[k + 1] if k + 1 < len(hist) else 0
        if hist[k] < min_points or hist[k] < lo or hist[k] < hi:
            continue
        zc = float(points[(z >= edges[k]) & (z < edges[k + 1]), 2].mean())
        band = points[np.abs(z - zc) <= band_m]
        if len(band) < min_points:
            continue
        pairs = Tree(band[:, :2]).query_pairs(1.6 * voxel, output_type="ndarray")
        from scipy.sparse import coo_matrix

        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(band), len(band)))
        n, lab = connected_components(g, directed=False)
        for c in range(n):
            q = band[lab == c]
            if len(q) < min_points:
                continue
            (cx, cy), (w, h), ang = cv2.minAreaRect(q[:, :2].astype(np.float32))
            a = np.radians(ang) + (0.0 if w >= h else np.pi / 2)
            T = np.eye(4)
            T[:3, 0] = [np.cos(a), np.sin(a), 0.0]
            T[:3, 1] = [-np.sin(a), np.cos(a), 0.0]
            T[:3, 3] = [cx, cy, zc]
            out.append((T, float(max(w, h)), float(min(w, h))))
    return out


def _fit_ends(cm: ClassModel, pts: np.ndarray, T_world_canon: np.ndarray, tol: float, min_aspect: float
              ) -> np.ndarray:
    """A stick's pose moved along its axis so that one of its ends meets the end of the seen points there.

    Point-to-plane ICP hardly feels a stick's axis (only its small end faces do). The points on its long faces end
    where the stick ends, or short of it: a depth camera loses 1-5 mm at edges, and a nearer thing may hide an end.
    Neither ever lengthens what is seen, so the end seen farther out decides (about 2 mm short on the cell's D435
    model, against 3.4 mm for the mean of both ends)."""
    ext = np.ptp(cm.rep.canon_points, axis=0)
    a = int(np.argmax(ext))
    if ext[a] < min_aspect * np.sort(ext)[-2]:
        return T_world_canon
    lo, hi = cm.rep.canon_points.min(0), cm.rep.canon_points.max(0)
    q = transform_points(invert(T_world_canon), pts)
    side = np.delete(np.arange(3), a)
    on = np.all((q[:, side] > lo[side] - tol) & (q[:, side] < hi[side] + tol), axis=1)
    on &= _surface_distance(cm, q) < tol
    s = q[on, a]
    if len(s) < 50:
        return T_world_canon
    d_lo, d_hi = np.percentile(s, 0.2) - lo[a], np.percentile(s, 99.8) - hi[a]  # inward > 0 at lo, < 0 at hi
    off = d_lo if d_lo < -d_hi else d_hi
    T = T_world_canon.copy()
    T[:3, 3] += off * T_world_canon[:3, a]
    return T


def _world_bounds(cm: ClassModel, T_world_canon: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned world box of the posed model, grown by `margin`."""
    e = cm.rep.canon_points.min(0), cm.rep.canon_points.max(0)
    corners = np.array([[e[i][0], e[j][1], e[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    w = transform_points(T_world_canon, corners)
    return w.min(0) - margin, w.max(0) + margin


def _surface_distance(cm: ClassModel, q: np.ndarray) -> np.ndarray:
    """Distance of canonical-frame points to the model surface: to the nearest sample's tangent plane when close
    (removes the sampling spacing from the distance), else to the sample itself."""
    d, i = cm.tree.query(q, k=1, distance_upper_bound=0.05)
    near = np.isfinite(d) & (d < 3 * SAMPLE_SPACING_M)
    out = d.copy()
    ii = i[near]
    plane = np.abs(np.einsum("ij,ij->i", q[near] - cm.rep.canon_points[ii], cm.rep.canon_normals[ii]))
    out[near] = np.minimum(plane, d[near])
    return out


def _horizontal_frame(points: np.ndarray) -> np.ndarray:
    """Frame with z up and x along the longer side of the cloud's minimum-area bounding rectangle in xy.

    Unlike principal axes, the rectangle follows the edges of a near-square board too.
    """
    import cv2

    c = points.mean(axis=0)
    (cx, cy), (w, h), ang = cv2.minAreaRect(points[:, :2].astype(np.float32))
    a = np.radians(ang) + (0.0 if w >= h else np.pi / 2)
    T = np.eye(4)
    T[:3, 0] = [np.cos(a), np.sin(a), 0.0]
    T[:3, 1] = [-np.sin(a), np.cos(a), 0.0]
    T[:3, 3] = [cx, cy, c[2]]
    return T


def _rot4(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _close(A: np.ndarray, B: np.ndarray, t: float = 0.01, r: float = 0.1) -> bool:
    dR = A[:3, :3].T @ B[:3, :3]
    ang = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
    return bool(np.linalg.norm(A[:3, 3] - B[:3, 3]) < t and ang < r)


def _body_pose(T_world_repcanon: np.ndarray, body: BodyModel) -> np.ndarray:
    """T_world_body of a class member from the representative's canonical pose (canon_b = G @ canon_rep)."""
    G = np.eye(4)
    G[:3, :3] = body.G_rep
    return T_world_repcanon @ invert(G) @ invert(body.T_body_canon)


def _repcanon_pose(T_world_body: np.ndarray, body: BodyModel) -> np.ndarray:
    """T_world_repcanon of a class member at T_world_body: the inverse of `_body_pose`."""
    G = np.eye(4)
    G[:3, :3] = body.G_rep
    return T_world_body @ body.T_body_canon @ G


def _icp(src: Any, tgt: Any, T_world_canon: np.ndarray, dists: list[float], iters: list[int],
         point_to_plane: bool = True) -> np.ndarray:
    """Refine T_world_canon by ICP of scene points (src, world) onto model points (tgt, canonical, normals)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = invert(T_world_canon)  # world -> canon
    for dmax, it in zip(dists, iters):
        est = (reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dmax)) if point_to_plane
               else reg.TransformationEstimationPointToPoint())
        res = reg.registration_icp(src, tgt, dmax, T, est, reg.ICPConvergenceCriteria(max_iteration=it))
        T = np.asarray(res.transformation)
    return invert(T)


def _render_compare(obs: Observation, model_world: np.ndarray, scale: int, tol: float
                    ) -> tuple[int, int, int, int, float]:
    """Project posed model points (z-buffer at 1/scale resolution) and compare with the observed depth.

    Returns pixel counts (visible: observed depth agrees; violation: the camera sees farther, i.e. through the
    model; occluded: something nearer; total: model pixels with an observation, inside the image).
    """
    K = obs.K
    h, w = obs.depth.shape
    hs, ws = (h + scale - 1) // scale, (w + scale - 1) // scale
    cam = transform_points(invert(obs.T_world_optical), model_world)
    cam = cam[cam[:, 2] > 0.05]
    uf = np.rint(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(np.int64)  # full-res pixel of each point
    vf = np.rint(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(np.int64)
    inside = (uf >= 0) & (uf < w) & (vf >= 0) & (vf < h)
    if not inside.any():
        return 0, 0, 0, 0, 1.0
    uf, vf, zz = uf[inside], vf[inside], cam[inside, 2]
    # per coarse pixel the nearest model point wins, and the observation is read at *that* point's own pixel
    # (a coarse pixel on the silhouette would otherwise read the table beside the part)
    order = np.argsort(-zz, kind="stable")  # far to near: with repeated indices the last write stays
    uf, vf, zz = uf[order], vf[order], zz[order]
    flat = (vf // scale) * ws + uf // scale
    zbuf = np.full(hs * ws, np.inf)
    src = np.zeros(hs * ws, np.int64)
    zbuf[flat] = zz
    src[flat] = vf * w + uf
    px = np.flatnonzero(np.isfinite(zbuf))
    obs_d = obs.depth.reshape(-1)[src[px]]
    zm = zbuf[px]
    valid = obs_d > 0
    dd = obs_d[valid] - zm[valid]
    vis = int((np.abs(dd) <= tol).sum())
    viol = int((dd > tol).sum())
    occ = int((dd < -tol).sum())
    return vis, viol, occ, int(valid.sum()), float(np.median(zm))


def detect_scene(bodies: list[dict[str, Any]], depth: np.ndarray, K: np.ndarray, T_world_optical: np.ndarray,
                 params: IdentifyParams | None = None, segmentation: np.ndarray | None = None) -> SceneResult:
    """One-shot convenience: models from body specs, then detect (tests, tools)."""
    ident = Identifier(params)
    ident.set_bodies(bodies)
    return ident.detect(depth, K, T_world_optical, segmentation=segmentation)
