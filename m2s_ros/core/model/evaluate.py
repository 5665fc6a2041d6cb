"""Pose metrics, as the paper reports them, per family and overall.

Per component, after the best assignment among equivalent components (the one that minimises the step's total
Chamfer distance):
- GD: geodesic rotation error (radians); GD_sym: the same up to the rotations the part's cloud is symmetric under
  (a board or a leg turned 180 degrees about a principal axis has the same shape);
- translation error ||t - t*|| (RMSE over components is reported);
- CD: Chamfer distance between the cloud placed by the prediction and by the target: squared distances, mean over
  points, summed over both directions (metres squared);
- PA: share of components with CD < 0.01;
- PA_step: share of steps whose mean component CD < 0.01.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Any, Sequence

import numpy as np
import torch

from .data import SYMMETRIES, StepSample, collate
from .losses import apply_pose, chamfer, match_components
from .net import PoseNet

PA_THRESHOLD = 0.01


def rotation_error(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between rotation matrices (..., 3, 3), in float64 for accuracy near zero."""
    c = ((Ra.double().transpose(-1, -2) @ Rb.double()).diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.acos(c.clamp(-1.0, 1.0))


@torch.no_grad()
def step_records(R: torch.Tensor, t: torch.Tensor, batch: dict[str, Any]) -> list[dict[str, Any]]:
    """Per-step metric records for predicted R (B,C,3,3), t (B,C,3) against a collated batch."""
    mask, equiv, points = batch["mask"], batch["equiv"], batch["points"]
    T = batch["T_cam_canon"]
    Rg, tg = T[..., :3, :3], T[..., :3, 3]
    B, C = mask.shape
    P = apply_pose(R, t, points)
    G = apply_pose(Rg, tg, points)
    # pairwise Chamfer (prediction i vs target j) for the assignment; only same-group pairs matter
    cd = torch.full((B, C, C), 1e9, dtype=torch.float64)
    same = (equiv[:, :, None] == equiv[:, None, :]) & mask[:, :, None] & mask[:, None, :]
    b_, i_, j_ = same.nonzero().unbind(1)
    if len(b_):
        cd[b_, i_, j_] = chamfer(P[b_, i_], G[b_, j_]).double()
    perm = torch.as_tensor(match_components(cd.numpy(), mask.numpy(), equiv.numpy()))
    idx = torch.arange(B)[:, None]
    cd_m = cd[idx, torch.arange(C)[None, :], perm]
    Rg_m = Rg[idx, perm]
    gd = rotation_error(R, Rg_m)
    # the same error up to the rotations each cloud is symmetric under (they give the same shape)
    sym = batch.get("sym")
    if sym is None:
        sym = torch.zeros(B, C, 1, dtype=torch.bool)
        sym[..., 0] = True
    S = torch.from_numpy(SYMMETRIES).to(R.dtype)[: sym.shape[-1]]
    gd_all = rotation_error(R[..., None, :, :], Rg_m[..., None, :, :] @ S)
    gd_sym = gd_all.masked_fill(~sym, float("inf")).min(-1).values
    te = (t - tg[idx, perm]).double().norm(dim=-1)
    out = []
    for b in range(B):
        v = mask[b]
        out.append({"family": batch["family"][b], "item_id": batch["item_id"][b],
                    "cd": cd_m[b, v].tolist(), "gd": gd[b, v].tolist(), "gd_sym": gd_sym[b, v].tolist(),
                    "te": te[b, v].tolist()})
    return out


@torch.no_grad()
def predict_records(model: PoseNet, samples: Sequence[StepSample], batch_size: int = 32,
                    progress: bool = False) -> list[dict[str, Any]]:
    """Run the model over samples and return one metric record per step."""
    model.eval()
    records: list[dict[str, Any]] = []
    starts = range(0, len(samples), batch_size)
    if progress:
        from tqdm import tqdm
        starts = tqdm(starts, desc="evaluate", unit="batch", leave=False)
    for s in starts:
        batch = collate(samples[s:s + batch_size])
        pred = model(batch["image"] if model.uses_image else None, batch["points"], batch["mask"], batch["equiv"])
        records += step_records(pred["R"], pred["t"], batch)
    return records


def aggregate(records: Sequence[dict[str, Any]], threshold: float = PA_THRESHOLD) -> dict[str, dict[str, float]]:
    """{family: {GD, RMSE, CD, PA, PA_step, n_steps, n_components}} plus "all"."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[r["family"]].append(r)
        groups["all"].append(r)
    out = {}
    for fam in sorted(groups, key=lambda f: (f == "all", f)):
        rs = groups[fam]
        cd = np.concatenate([r["cd"] for r in rs])
        gd = np.concatenate([r["gd"] for r in rs])
        gd_sym = np.concatenate([r.get("gd_sym", r["gd"]) for r in rs])
        te = np.concatenate([r["te"] for r in rs])
        step_ok = [float(np.mean(r["cd"]) < threshold) for r in rs]
        out[fam] = {"GD": float(gd.mean()), "GD_sym": float(gd_sym.mean()),
                    "RMSE": float(np.sqrt(np.mean(te ** 2))), "CD": float(cd.mean()),
                    "PA": float(np.mean(cd < threshold)), "PA_step": float(np.mean(step_ok)),
                    "n_steps": len(rs), "n_components": int(len(cd))}
    return out


def evaluate_model(model: PoseNet, samples: Sequence[StepSample], batch_size: int = 32,
                   progress: bool = False) -> dict[str, dict[str, float]]:
    """Metrics per family and overall for a model on samples."""
    return aggregate(predict_records(model, samples, batch_size, progress))
