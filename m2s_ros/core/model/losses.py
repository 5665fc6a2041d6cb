"""Training losses of the pose network, minimised over permutations of equivalent components.

Per component c with canonical cloud X_c, predicted pose (R, t) and target pose (R*, t*):
- rotation: geodesic angle between R and R* (radians), R* up to the rotations the cloud is symmetric under;
- translation: ||t - t*||^2;
- Chamfer: squared nearest-neighbour distances, mean over points, summed over both directions, between R X_c + t and
  R* X_c + t*;
- point MSE: mean over points of ||(R x + t) - (R* x + t*)||^2 (same points, known correspondence; same flip);
- equivalence: for each pair of equivalent components, relu(d* - d) with d the distance between their predicted
  centres and d* the target distance: zero at the target, it grows as equivalent components collapse onto each other.
Weights 1, 1, 1, 20, 0.1 by default. Assigning predictions to targets within an equivalence group is a linear
assignment problem because the per-component terms add up, so the minimum over all permutations is found exactly
with the Hungarian method (the equivalence term, a pair term, is evaluated after that assignment).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from .data import SYMMETRIES

_BIG = 1e9


@dataclass
class LossWeights:
    rot: float = 1.0
    trans: float = 1.0
    chamfer: float = 1.0
    point_mse: float = 20.0
    equiv: float = 0.1
    # Chamfer on the first this-many points (clouds are in random order): it is O(N^2); 128 is 5x cheaper than 256
    chamfer_points: int = 128


def geodesic(Ra: torch.Tensor, Rb: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Geodesic angle between rotation matrices (..., 3, 3), as a loss.

    The cosine is clamped away from +-1 so the gradient stays finite, and the angle of the clamp (about 1.4e-3 rad)
    is subtracted so the loss is exactly zero at the target.
    """
    c = ((Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    floor = torch.acos(torch.tensor(1.0 - eps, dtype=c.dtype, device=c.device))  # in c's precision
    return (torch.acos(c.clamp(-1.0 + eps, 1.0 - eps)) - floor).clamp(min=0.0)


def chamfer(P: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """Chamfer distance (..., N, 3) x (..., M, 3) -> (...): squared distances, mean over points, both directions."""
    # the direct (not matrix-product) distance kernel: exact zero for identical clouds, and faster here
    d = torch.cdist(P, Q, compute_mode="donot_use_mm_for_euclid_dist").pow(2)
    return d.min(-1).values.mean(-1) + d.min(-2).values.mean(-1)


def apply_pose(R: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3), t (..., 3), X (..., N, 3) -> R X + t."""
    return X @ R.transpose(-1, -2) + t[..., None, :]


_SYMMETRIES = torch.from_numpy(SYMMETRIES)


def symmetric_terms(R: torch.Tensor, t: torch.Tensor, Rg: torch.Tensor, tg: torch.Tensor, X: torch.Tensor,
               allowed: torch.Tensor | None, w: "LossWeights") -> tuple[torch.Tensor, torch.Tensor]:
    """(rotation, point-MSE) terms (...) against the best allowed symmetric variant of the target.

    R, Rg (..., 3, 3); t, tg (..., 3); X (..., N, 3); allowed (..., K) bool over `data.SYMMETRIES` (0, the
    identity, always allowed) or None for no symmetry. A rotation S of the canonical frame that maps the cloud onto
    itself gives the same placed shape, so the target is only defined up to it (Rg S): the terms take the best
    allowed one (chosen without gradient, as the permutation is).
    """
    if allowed is None or not bool(allowed[..., 1:].any()):
        return geodesic(R, Rg), (apply_pose(R, t, X) - apply_pose(Rg, tg, X)).pow(2).sum(-1).mean(-1)
    S = _SYMMETRIES.to(Rg.dtype).to(Rg.device)[: allowed.shape[-1]]  # (K, 3, 3)
    Rf = Rg[..., None, :, :] @ S                                 # (..., K, 3, 3) = Rg S_k
    rot = geodesic(R[..., None, :, :], Rf)                       # (..., K)
    P = apply_pose(R, t, X)[..., None, :, :]                     # (..., 1, N, 3)
    G = apply_pose(Rf, tg[..., None, :], X[..., None, :, :])     # (..., K, N, 3)
    mse = (P - G).pow(2).sum(-1).mean(-1)                        # (..., K)
    with torch.no_grad():
        cost = (w.rot * rot + w.point_mse * mse).masked_fill(~allowed, float("inf"))
        k = cost.argmin(-1, keepdim=True)
    return rot.gather(-1, k)[..., 0], mse.gather(-1, k)[..., 0]


def match_components(cost: np.ndarray, mask: np.ndarray, equiv: np.ndarray) -> np.ndarray:
    """Best assignment per sample: perm (B, C) such that prediction c is compared with target perm[c].

    cost (B, C, C) is the cost of prediction i against target j; only equivalent, valid pairs may be assigned.
    """
    B, C, _ = cost.shape
    perm = np.tile(np.arange(C), (B, 1))
    for b in range(B):
        valid = np.flatnonzero(mask[b])
        if len(valid) < 2:
            continue
        e = equiv[b, valid]
        if len(np.unique(e)) == len(e):
            continue  # nothing interchangeable in this sample
        sub = cost[b][np.ix_(valid, valid)].copy()
        sub[e[:, None] != e[None, :]] = _BIG
        rows, cols = linear_sum_assignment(sub)
        perm[b, valid[rows]] = valid[cols]
    return perm


def _pair_indices(mask: torch.Tensor, equiv: torch.Tensor) -> torch.Tensor:
    """(K, 3) index triples (b, i, j), i != j, of valid equivalent pairs."""
    same = (equiv[:, :, None] == equiv[:, None, :]) & mask[:, :, None] & mask[:, None, :]
    same &= ~torch.eye(mask.shape[1], dtype=torch.bool, device=mask.device)
    return same.nonzero()


def pose_loss(pred: dict[str, torch.Tensor], T_gt: torch.Tensor, points: torch.Tensor, mask: torch.Tensor,
              equiv: torch.Tensor, weights: LossWeights | None = None, permute: bool = True,
              sym: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
    """Total loss (scalar), its terms (floats, unweighted, mean over valid components) and the assignment (B, C).

    pred: {"R": (B,C,3,3), "t": (B,C,3)}; T_gt (B,C,4,4) targets T_cam_canon; points (B,C,N,3) canonical clouds;
    sym (B,C,K) bool: which of `data.SYMMETRIES` map each cloud onto itself (`data.cloud_symmetries`), or None.
    """
    w = weights or LossWeights()
    mask = mask.bool()
    R, t = pred["R"], pred["t"]
    Rg, tg = T_gt[..., :3, :3], T_gt[..., :3, 3]
    B, C = mask.shape
    P = apply_pose(R, t, points)  # predicted placement of each component's own cloud
    k = w.chamfer_points

    perm = torch.arange(C, device=mask.device).expand(B, C)
    if permute:
        pairs = _pair_indices(mask, equiv)
        if len(pairs):
            with torch.no_grad():
                # cost of every (prediction i, target j) pair that may be swapped, with all per-component terms
                b, i, j = pairs.unbind(1)
                Gij = apply_pose(Rg[b, j], tg[b, j], points[b, i])
                rot_p, mse_p = symmetric_terms(R[b, i], t[b, i], Rg[b, j], tg[b, j], points[b, i],
                                          None if sym is None else sym[b, i], w)
                cost_pairs = (w.rot * rot_p + w.trans * (t[b, i] - tg[b, j]).pow(2).sum(-1)
                              + w.chamfer * chamfer(P[b, i, :k], Gij[:, :k]) + w.point_mse * mse_p)
                G = apply_pose(Rg, tg, points)
                rot_d, mse_d = symmetric_terms(R, t, Rg, tg, points, sym, w)
                diag = (w.rot * rot_d + w.trans * (t - tg).pow(2).sum(-1)
                        + w.chamfer * chamfer(P[:, :, :k], G[:, :, :k]) + w.point_mse * mse_d)
                cost = torch.full((B, C, C), _BIG, dtype=P.dtype, device=P.device)
                idx = torch.arange(C, device=P.device)
                cost[:, idx, idx] = diag
                cost[b, i, j] = cost_pairs
            perm = torch.as_tensor(match_components(cost.cpu().numpy(), mask.cpu().numpy(), equiv.cpu().numpy()),
                                   device=mask.device)
    Rg_m = torch.gather(Rg, 1, perm[..., None, None].expand(-1, -1, 3, 3))
    tg_m = torch.gather(tg, 1, perm[..., None].expand(-1, -1, 3))
    G = apply_pose(Rg_m, tg_m, points)

    m = mask.to(P.dtype)
    n = m.sum().clamp(min=1.0)
    rot_c, mse_c = symmetric_terms(R, t, Rg_m, tg_m, points, sym, w)
    l_rot = (rot_c * m).sum() / n
    l_trans = ((t - tg_m).pow(2).sum(-1) * m).sum() / n
    l_cd = (chamfer(P[:, :, :k], G[:, :, :k]) * m).sum() / n
    l_mse = (mse_c * m).sum() / n

    pairs = _pair_indices(mask, equiv)
    if len(pairs):
        b, i, j = pairs.unbind(1)
        d_pred = (t[b, i] - t[b, j]).norm(dim=-1)
        d_gt = (tg_m[b, i] - tg_m[b, j]).norm(dim=-1)
        l_eq = torch.relu(d_gt - d_pred).mean()
    else:
        l_eq = P.new_zeros(())
    total = w.rot * l_rot + w.trans * l_trans + w.chamfer * l_cd + w.point_mse * l_mse + w.equiv * l_eq
    terms = {name: float(v.detach()) for name, v in (("rot", l_rot), ("trans", l_trans), ("chamfer", l_cd),
                                                      ("point_mse", l_mse), ("equiv", l_eq), ("total", total))}
    return total, terms, perm
