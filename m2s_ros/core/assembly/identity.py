"""Identical parts: which one is which, and what trading places means for their poses. ROS-free.

Perception and the simulator cannot tell identical parts apart, and identical parts may trade slots (the result is
the same item). Everything that keeps identities straight lives here, for the runner (targets) and the executive
(perception's and the simulator's names for a part, the simulator's insertion error):

- `identical_classes`: bodies that may trade places (one-part bodies of one equivalence group);
- `match_nearest`: the Hungarian assignment of one set of centres to another;
- `assign_identical`: identical movers trade targets so that each takes the slot nearest to where it lies;
- `resolve_identities`: a detection's ids kept to where each part is expected;
- `simulator_id`: the simulator's name for one of our bodies;
- `pose_as_part`, `off_target_details`: what the simulator says about an insertion, in our part's terms.

Our part k is body `p<k>` until it is fastened into another body (which keeps its base's id).
"""
from __future__ import annotations

import re
from typing import Any, Iterable, Mapping, MutableMapping, Sequence

import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment

from m2s_ros.core.geometry import invert, pca_canonical_frame, transform_points


def body_id(part: int) -> str:
    """Our id of part `part` as a body (also the simulator's and perception's name for it)."""
    return f"p{part}"


def part_of(body: str) -> int:
    """The part a `p<k>` id names."""
    return int(body[1:])


def part_centre(mesh: trimesh.Trimesh, T_world_part: np.ndarray) -> np.ndarray:
    """World position of the part's mesh centroid when its mesh frame is at `T_world_part`."""
    return transform_points(T_world_part, np.asarray(mesh.centroid)[None])[0]


def canonical_frame(mesh: trimesh.Trimesh) -> np.ndarray:
    """The part's PCA frame in its mesh frame: identical parts coincide in it, wherever their meshes are stored."""
    return pca_canonical_frame(np.asarray(mesh.vertices))


def swapped_pose(T_world_j: np.ndarray, C_i: np.ndarray, C_j: np.ndarray) -> np.ndarray:
    """Mesh-frame pose of part i put where part j is (`T_world_j`), through their canonical frames `C_i`, `C_j`."""
    return T_world_j @ C_j @ invert(C_i)


def identical_classes(bodies: Mapping[str, Sequence[int]], equivalence: Iterable[Sequence[int]]) -> list[list[str]]:
    """Ids of the one-part `bodies` ({id: parts}) that may trade places: per equivalence group with two or more
    of them, in the order of `bodies`."""
    groups = {tuple(g) for g in equivalence if len(g) > 1}
    eq_of = {p: frozenset(g) for g in groups for p in g}
    buckets: dict[Any, list[str]] = {}
    for bid, parts in bodies.items():
        if len(parts) == 1 and parts[0] in eq_of:
            buckets.setdefault(eq_of[parts[0]], []).append(bid)
    return [ids for ids in buckets.values() if len(ids) > 1]


def match_nearest(here: np.ndarray, there: np.ndarray) -> list[tuple[int, int]]:
    """(row, column) pairs of the assignment of points `here` to points `there` (any dimension; with unequal counts,
    as many pairs as the fewer) with the least total distance (the Hungarian method)."""
    cost = np.linalg.norm(np.asarray(here, float)[:, None, :] - np.asarray(there, float)[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols)]


def assign_identical(classes: Iterable[Sequence[str]], parts: Mapping[str, int], targets: Mapping[str, np.ndarray],
                     poses: Mapping[str, np.ndarray], meshes: Mapping[int, trimesh.Trimesh],
                     canonical: MutableMapping[int, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Identical movers trade targets (the result is the same item): each class (`identical_classes`, movers only)
    is assigned by the Hungarian method on the horizontal travel from where each part lies (`poses`) to each slot
    (`targets`), so a part takes the free slot on its own side of the table rather than one only the far arm could
    reach. `parts`: each body's one part; `canonical`: a cache of PCA frames per part (filled as needed)."""
    canonical = {} if canonical is None else canonical

    def frame(p: int) -> np.ndarray:
        if p not in canonical:
            canonical[p] = canonical_frame(meshes[p])
        return canonical[p]

    out = dict(targets)
    for ids in classes:
        if len(ids) < 2:
            continue
        here = np.array([part_centre(meshes[parts[i]], poses[i]) for i in ids])
        slots = np.array([part_centre(meshes[parts[j]], targets[j]) for j in ids])
        for r, c in match_nearest(here[:, :2], slots[:, :2]):
            i, j = ids[r], ids[c]
            # part i in part j's slot: map i's shape onto j's through their shared canonical frame
            out[i] = swapped_pose(targets[j], frame(parts[i]), frame(parts[j]))
    return out


def resolve_identities(seen: Mapping[str, np.ndarray], expected: Mapping[str, np.ndarray],
                       equivalence: Iterable[Sequence[int]], meshes: Mapping[int, trimesh.Trimesh],
                       single: Iterable[str]) -> dict[str, np.ndarray]:
    """Perception cannot tell identical parts apart: keep each one's identity by where it is expected. Per
    equivalence group, the one-part bodies (`single`) both seen and expected trade the seen poses so that each id
    gets the detection nearest (3-D centroid distance, Hungarian) to where it was expected, in its own mesh frame."""
    single = set(single)
    out = dict(seen)
    for group in equivalence:
        members = [body_id(p) for p in group if body_id(p) in single]
        dets = [i for i in members if i in seen]
        exps = [i for i in members if i in expected]
        if not dets or not exps or (len(exps) < 2 and dets == exps):
            continue
        # any detection may be any expected id: one that was not seen (a slat fastened edge-on to the camera) must
        # not lend its label to a twin seen where another id is expected
        centre = np.array([part_centre(meshes[part_of(i)], seen[i]) for i in dets])
        expect = np.array([part_centre(meshes[part_of(i)], expected[i]) for i in exps])
        pairs = match_nearest(centre, expect)
        for i in dets:
            out.pop(i, None)
        taken = {exps[c] for _, c in pairs}
        spare = [i for i in members if i not in taken and i not in expected]
        for r, c in pairs:
            # the detection is in the mesh frame of the id perception gave it; identical parts' meshes are stored
            # in different places (the assembled item's), so it is re-expressed in the frame of the id it keeps
            out[exps[c]] = pose_as_part(seen[dets[r]], part_of(dets[r]), part_of(exps[c]), meshes)
        for r in sorted(set(range(len(dets))) - {r for r, _ in pairs}):  # more seen than expected: unexpected ids
            if spare:
                i = spare.pop(0)
                out[i] = pose_as_part(seen[dets[r]], part_of(dets[r]), part_of(i), meshes)
    return out


def simulator_id(body: str, seen_pose: np.ndarray | None, truth: Mapping[str, np.ndarray],
                 equivalence: Iterable[Sequence[int]], meshes: Mapping[int, trimesh.Trimesh]) -> str:
    """The simulator's name for one of our bodies: identical parts may be told apart differently by perception, so
    it is the identical simulator part (`truth`: its part poses) whose centroid lies nearest to where we saw ours
    (`seen_pose`; None: not seen, our own id)."""
    part = part_of(body)
    group = next((list(g) for g in equivalence if part in g), [part])
    if seen_pose is None or len(group) == 1:
        return body
    seen = part_centre(meshes[part], seen_pose)
    cands = [body_id(q) for q in group if body_id(q) in truth]
    return min(cands, key=lambda q: np.linalg.norm(part_centre(meshes[part_of(q)], truth[q]) - seen))


def pose_as_part(T_world_q: np.ndarray, q: int, i: int, meshes: Mapping[int, trimesh.Trimesh]) -> np.ndarray:
    """Mesh-frame pose of our part `i` where the simulator holds its identical part `q` at `T_world_q`: the same
    shape in the same place, in i's mesh frame."""
    if q == i:
        return T_world_q
    from m2s_ros.core.sim.design import shape_map

    return T_world_q @ shape_map(meshes[i].vertices, meshes[q].vertices)


_OFF_TARGET_ERRORS = re.compile(r"position_error ([-+.0-9eE]+|inf) m, angle_error ([-+.0-9eE]+|inf) rad")


def off_target_details(message: str) -> dict[str, Any]:
    """The measured design error out of the simulator's off_target message (the error reply carries only text)."""
    m = _OFF_TARGET_ERRORS.search(message)
    return {"position_error": float(m.group(1)), "angle_error": float(m.group(2))} if m else {}


MIN_CONFIRM_POINTS = 80  # scene points a pose must explain to stand as a hypothesis (perception's min_inliers)
JUMP_M = 0.05  # a body detected this far from where it was last seen or put is tested against the image


def hypothesis_holds(there: Mapping[str, Any], detected: Mapping[str, Any]) -> bool:
    """Scores of one image (perception's compare) at the pose the cell believes (where the world fastened a part,
    where it was last seen) and at a detection that disagrees: the belief stands when enough of the image is
    explained there and at least as well as by the detection."""
    return int(there["n_points"]) >= MIN_CONFIRM_POINTS and float(there["score"]) >= float(detected["score"])


def jumped(bodies: Iterable[Any], seen: Mapping[str, np.ndarray], expected: Mapping[str, np.ndarray],
           meshes: Mapping[int, trimesh.Trimesh], min_jump: float = JUMP_M) -> dict[str, float]:
    """Bodies (with `.id`, `.parts`, `.offsets`) detected at least `min_jump` from where they were expected, measured
    at their first part's centroid: {id: distance}."""
    out = {}
    for b in bodies:
        if b.id in seen and b.id in expected:
            p = b.parts[0]
            d = float(np.linalg.norm(part_centre(meshes[p], seen[b.id] @ b.offsets[p])
                                     - part_centre(meshes[p], expected[b.id] @ b.offsets[p])))
            if d >= min_jump:
                out[b.id] = d
    return out

