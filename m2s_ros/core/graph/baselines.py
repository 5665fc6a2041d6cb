"""Baselines from the IKEA-Manual / Manual2Skill evaluation.

* SingleStep: one root whose children are all parts.
* GeoCluster: repeatedly joins the components whose shapes are most alike into one step, building a deeper tree.
  The original extracts features with a pre-trained DGCNN; no such weights are reachable here, so this version
  uses the hand-made descriptors of :mod:`shape` (log area, principal spreads and extents, a D2 histogram), and
  its output says so. Its thresholds were set by hand, not tuned on the benchmark.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .shape import Shape, merge_shapes
from .tree import Nested

log = logging.getLogger(__name__)

GEO_CLUSTER_NOTE = ("GeoCluster with hand-made shape descriptors (log area, principal spreads and extents, D2 "
                    "histogram) in place of the original's pre-trained DGCNN features, which are not available here; "
                    "parts without a mesh join only at the root")


def single_step(part_ids: Sequence[int]) -> Nested:
    """The flat plan: everything joined in one step."""
    return sorted(int(p) for p in part_ids)


@dataclass(frozen=True)
class GeoClusterConfig:
    threshold: float = 1.0     # feature distance under which components count as alike
    slack: float = 0.25        # members within closest-distance + slack join the same step
    missing_far: bool = True   # a part without a mesh is never grouped before the root


def geo_cluster(part_ids: Sequence[int], shapes: dict[int, Shape | None],
                config: GeoClusterConfig = GeoClusterConfig()) -> Nested:
    """GeoCluster plan over ``part_ids`` from each part's shape (None = mesh absent)."""
    comps: list[tuple[Nested, Shape | None]] = [(int(p), shapes.get(int(p))) for p in sorted(part_ids)]
    if len(comps) < 2:
        return [c for c, _ in comps]
    while len(comps) > 2:
        feats = [s.features() if s is not None else None for _, s in comps]
        n = len(comps)
        d = np.full((n, n), np.inf)
        for i in range(n):
            for j in range(i + 1, n):
                if feats[i] is not None and feats[j] is not None:
                    d[i, j] = d[j, i] = float(np.linalg.norm(feats[i] - feats[j]))
        i, j = np.unravel_index(np.argmin(d), d.shape)
        dmin = d[i, j]
        if not np.isfinite(dmin) or dmin > config.threshold:
            break
        group = sorted({int(i), int(j)} | {k for k in range(n)
                                           if min(d[i, k], d[j, k]) <= dmin + config.slack})
        if len(group) == n:
            break  # everything alike: that is the root step
        members = [comps[k] for k in group]
        known = [s for _, s in members if s is not None]
        merged = (sorted((c for c, _ in members), key=_first_leaf),
                  merge_shapes(known) if len(known) == len(members) else None)
        comps = [c for k, c in enumerate(comps) if k not in group] + [merged]
    return sorted((c for c, _ in comps), key=_first_leaf)


def _first_leaf(n: Nested) -> int:
    while isinstance(n, list):
        n = min(n, key=_first_leaf)
    return n
