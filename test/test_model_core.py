"""Pose network, losses, training and checkpoints on synthetic tensors of the dataset contract's shapes."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from m2s_ros.core.geometry import transform_points
from m2s_ros.core.model.checkpoint import load_model, save_checkpoint
from m2s_ros.core.model.data import SYMMETRIES, cloud_symmetries, collate, synthetic_samples
from m2s_ros.core.model.evaluate import aggregate, step_records
from m2s_ros.core.model.inference import PoseEstimator
from m2s_ros.core.model.losses import LossWeights, pose_loss
from m2s_ros.core.model.net import VARIANTS, ModelConfig, build_model, matrix_to_rotation_6d, rotation_6d_to_matrix

torch.set_num_threads(1)

TINY = dict(image_size=64, n_points=128, width_mult=0.35, aspp_channels=32, d_model=64, sa1=(32, 8), sa2=(8, 8),
            point_widths1=(32, 32), point_widths2=(64, 64), point_widths3=(64,), n_heads=4, ff_dim=128,
            head_hidden=(64, 32))


def tiny(variant: str = "ours") -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(ModelConfig(variant=variant, **TINY)).eval()


def batch_of(n: int = 4, seed: int = 0, components=(2, 3, 4, 5)) -> dict:
    return collate(synthetic_samples(n, seed, TINY["image_size"], TINY["n_points"], components))


@pytest.mark.parametrize("variant", VARIANTS)
def test_output_shapes_for_variable_component_counts(variant):
    model = tiny(variant)
    for comps in ((2,), (3, 5), (6,)):
        b = batch_of(3, 1, comps)
        out = model(b["image"], b["points"], b["mask"], b["equiv"])
        B, C = b["mask"].shape
        assert out["t"].shape == (B, C, 3) and out["R"].shape == (B, C, 3, 3) and out["rot6d"].shape == (B, C, 6)
        assert torch.isfinite(out["t"]).all() and torch.isfinite(out["R"]).all()
        RtR = out["R"] @ out["R"].transpose(-1, -2)
        assert torch.allclose(RtR, torch.eye(3).expand_as(RtR), atol=1e-5)
        assert torch.allclose(torch.linalg.det(out["R"]), torch.ones(B, C), atol=1e-5)


def test_padding_does_not_change_real_outputs():
    model = tiny()
    s = synthetic_samples(2, 3, TINY["image_size"], TINY["n_points"], (2, 5))
    small = [x for x in s if len(x.equiv) == 2] or s[:1]
    alone = collate(small[:1])
    padded = collate(small[:1] + [x for x in s if len(x.equiv) == 5][:1])
    a = model(alone["image"], alone["points"], alone["mask"], alone["equiv"])
    p = model(padded["image"], padded["points"], padded["mask"], padded["equiv"])
    C = alone["mask"].shape[1]
    assert torch.allclose(a["t"][0], p["t"][0, :C], atol=1e-5)
    assert torch.allclose(a["R"][0], p["R"][0, :C], atol=1e-5)


def test_rotation_6d_round_trip():
    R = torch.from_numpy(Rotation.random(10, random_state=0).as_matrix()).float()
    assert torch.allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-6)


@pytest.mark.parametrize("variant", ["ours", "mean_max", "no_image"])
def test_permuting_equivalent_components_permutes_outputs(variant):
    """Equivalent components with identical clouds: any reordering of the input slots gives the same set of poses."""
    model = tiny(variant)
    b = batch_of(1, 4, (5,))
    b["points"][0, 2:] = b["points"][0, 1]  # components 1..4 identical (one group)
    out = model(b["image"], b["points"], b["mask"], b["equiv"])
    perm = torch.tensor([0, 3, 1, 4, 2])
    out_p = model(b["image"], b["points"][:, perm], b["mask"][:, perm], b["equiv"][:, perm])
    # the unique component keeps its pose; the group's poses are the same set (instances are assigned by rank)
    assert torch.allclose(out["t"][0, 0], out_p["t"][0, 0], atol=1e-5)
    key = lambda t: sorted(map(tuple, t.round(decimals=4).tolist()))
    assert key(out["t"][0, 1:]) == key(out_p["t"][0, 1:])


def test_loss_invariant_to_permuting_equivalent_targets():
    model = tiny()
    b = batch_of(2, 5, (5,))
    out = model(b["image"], b["points"], b["mask"], b["equiv"])
    loss, _, _ = pose_loss(out, b["T_cam_canon"], b["points"], b["mask"], b["equiv"])
    T = b["T_cam_canon"].clone()
    T[:, 1:] = T[:, [2, 4, 1, 3]]  # swap the targets of the equivalent components 1..4
    loss_p, _, _ = pose_loss(out, T, b["points"], b["mask"], b["equiv"])
    assert float(loss_p.detach()) == pytest.approx(float(loss.detach()), rel=1e-5)
    # a perfect prediction stays perfect against swapped targets, unless permutations are not minimised over
    gt = _gt_pred(b)
    assert float(pose_loss(gt, T, b["points"], b["mask"], b["equiv"])[0]) == pytest.approx(0.0, abs=1e-6)
    assert float(pose_loss(gt, T, b["points"], b["mask"], b["equiv"], permute=False)[0]) > 0.1


def _gt_pred(b: dict) -> dict:
    T = b["T_cam_canon"]
    return {"R": T[..., :3, :3].clone(), "t": T[..., :3, 3].clone()}


@pytest.mark.parametrize("term", ["rot", "trans", "chamfer", "point_mse", "equiv"])
def test_each_loss_zero_at_ground_truth_and_growing_away(term):
    b = batch_of(3, 6, (4, 5))
    only = {k: 0.0 for k in ("rot", "trans", "chamfer", "point_mse", "equiv")}
    only[term] = 1.0
    w = LossWeights(**only)
    args = (b["T_cam_canon"], b["points"], b["mask"], b["equiv"], w)
    loss0, terms0, _ = pose_loss(_gt_pred(b), *args)
    assert float(loss0) == pytest.approx(0.0, abs=1e-6)
    assert terms0[term] == pytest.approx(0.0, abs=1e-6)
    values = []
    for scale in (0.05, 0.2, 0.5):
        pred = _gt_pred(b)
        if term == "equiv":
            # pull the equivalent components towards their common centre: the term grows as they collapse
            group = b["equiv"] == 1
            centre = (pred["t"] * group[..., None]).sum(1, keepdim=True) / group.sum(1)[:, None, None]
            pred["t"] = torch.where(group[..., None], pred["t"] + scale * 2 * (centre - pred["t"]), pred["t"])
        else:
            dR = torch.from_numpy(Rotation.from_rotvec([scale * 2, 0.0, 0.0]).as_matrix()).float()
            pred["R"] = pred["R"] @ dR
            pred["t"] = pred["t"] + scale * torch.tensor([0.1, -0.05, 0.08])
        loss, _, _ = pose_loss(pred, *args)
        values.append(float(loss))
    assert values[0] > 1e-6 and values[0] < values[1] < values[2]


def test_tiny_overfit_drives_loss_down():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY))
    b = batch_of(4, 7, (3,))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        model.train()
        out = model(b["image"], b["points"], b["mask"], b["equiv"])
        loss, _, _ = pose_loss(out, b["T_cam_canon"], b["points"], b["mask"], b["equiv"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3])


@pytest.mark.parametrize("fp16", [False, True])
def test_checkpoint_round_trip_identical_outputs(tmp_path, fp16):
    model = tiny("mean_max")
    b = batch_of(2, 8)
    if fp16:  # fp16 storage: round the weights first so the reloaded model must match exactly
        with torch.no_grad():
            for p in model.parameters():
                p.copy_(p.half().float())
            for name, buf in model.named_buffers():
                if buf.is_floating_point():
                    buf.copy_(buf.half().float())
    path = save_checkpoint(tmp_path / "m.pt", model, {"name": "t"}, {"step": 3}, fp16=fp16)
    loaded, ckpt = load_model(path)
    assert ckpt["meta"]["step"] == 3 and ckpt["model_config"]["variant"] == "mean_max"
    assert "optimizer" not in ckpt and ckpt["dtype"] == ("float16" if fp16 else "float32")
    o1 = model(b["image"], b["points"], b["mask"], b["equiv"])
    o2 = loaded(b["image"], b["points"], b["mask"], b["equiv"])
    assert torch.equal(o1["t"], o2["t"]) and torch.equal(o1["R"], o2["R"])


def test_metrics_perfect_prediction_and_permutation():
    b = batch_of(3, 9, (5,))
    T = b["T_cam_canon"]
    R, t = T[..., :3, :3].clone(), T[..., :3, 3].clone()
    # predictions of equivalent components swapped: still perfect after the best assignment
    R[:, [1, 2]] = R[:, [2, 1]]
    t[:, [1, 2]] = t[:, [2, 1]]
    m = aggregate(step_records(R, t, b))["all"]
    assert m["PA"] == 1.0 and m["PA_step"] == 1.0 and m["CD"] < 1e-10 and m["RMSE"] < 1e-6 and m["GD"] < 1e-3
    t_off = T[..., :3, 3] + 0.2
    m = aggregate(step_records(T[..., :3, :3], t_off, b))["all"]
    assert m["PA"] == 0.0 and m["RMSE"] == pytest.approx(0.2 * np.sqrt(3), rel=1e-4)


def test_inference_canonicalises_clouds_and_checks_input(tmp_path):
    model = tiny()
    est = PoseEstimator(model)
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(300, 3)) * [0.3, 0.1, 0.02]
    T_obj = np.eye(4)
    T_obj[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    T_obj[:3, 3] = [1.0, 2.0, 3.0]
    moved = transform_points(T_obj, cloud)
    image = np.full((100, 80), 255, np.uint8)
    a = est.estimate(image, [cloud, cloud[:200] * 0.5], [0, 1])
    b = est.estimate(image, [moved, cloud[:200] * 0.5], [0, 1])
    assert len(a) == 2 and a[0].T_cam_canon.shape == (4, 4)
    # the canonical frame follows the cloud; the prediction does not depend on the input frame
    assert np.allclose(b[0].T_mesh_canon, T_obj @ a[0].T_mesh_canon, atol=1e-6)
    assert np.allclose(a[0].T_cam_canon, b[0].T_cam_canon, atol=1e-4)
    assert np.allclose(b[0].T_cam_mesh @ T_obj, a[0].T_cam_mesh, atol=1e-4)
    with pytest.raises(ValueError, match="no components"):
        est.estimate(image, [])
    with pytest.raises(ValueError, match="NaN"):
        est.estimate(image, [np.full((10, 3), np.nan)])
    with pytest.raises(ValueError, match="at least 3"):
        est.estimate(image, [np.zeros((0, 3))])
    with pytest.raises(ValueError, match="image"):
        est.estimate(np.zeros((0,)), [cloud])


def test_symmetry_flips_detects_symmetric_parts():
    rng = np.random.default_rng(0)
    box = rng.uniform(-1, 1, size=(512, 3)) * [0.3, 0.05, 0.02]          # symmetric about all principal planes
    wedge = box.copy()
    wedge[:, 1] += 0.3 * (wedge[:, 0] + 0.3) ** 2                          # bent: only the flip about x stays
    flags = cloud_symmetries(np.stack([box, wedge]).astype(np.float32))
    assert flags[0, :4].all()  # the sign flips of the box's PCA frame
    assert flags[1, 0] and not flags[1, 1] and not flags[1, 3]


def test_symmetry_aware_loss_accepts_flipped_target():
    b = batch_of(2, 10, (3,))
    pred = _gt_pred(b)
    pred["R"] = pred["R"] @ torch.from_numpy(SYMMETRIES[1])  # a 180-degree turn about the first principal axis
    args = (b["T_cam_canon"], b["points"], b["mask"], b["equiv"], LossWeights(chamfer=0.0))
    sym = torch.zeros(*b["mask"].shape, len(SYMMETRIES), dtype=torch.bool)
    sym[..., 0] = True
    plain, _, _ = pose_loss(pred, *args, sym=sym)
    sym[..., 1] = True
    aware, terms, _ = pose_loss(pred, *args, sym=sym)
    assert float(plain) > 1.0 and float(aware) == pytest.approx(0.0, abs=1e-5)
    assert aggregate(step_records(pred["R"], pred["t"], {**b, "sym": sym}))["all"]["GD_sym"] < 1e-3


def test_sticks_are_symmetric_under_turns_about_their_long_axis_and_boards_are_not():
    from scipy.spatial.transform import Rotation as Rot

    from m2s_ros.core.geometry import canonicalize

    rng = np.random.default_rng(1)
    u = rng.uniform(0, 2 * np.pi, 512)
    stick = np.c_[rng.uniform(-0.22, 0.22, 512), 0.017 * np.cos(u), 0.017 * np.sin(u)]   # a round leg's surface
    board = rng.uniform(-1, 1, size=(512, 3)) * [0.2, 0.12, 0.01]
    clouds = np.stack([canonicalize(c)[0] for c in (stick, board)]).astype(np.float32)
    flags = cloud_symmetries(clouds)
    turn = next(k for k, S in enumerate(SYMMETRIES) if np.allclose(S, Rot.from_euler("x", 45, degrees=True).as_matrix(), atol=1e-6))
    assert flags[0, turn] and not flags[1, turn]
    # the loss then accepts the turned stick as exact
    b = batch_of(1, 4, (2,))
    b["points"][0, 0] = torch.from_numpy(clouds[0][: b["points"].shape[2]])
    pred = _gt_pred(b)
    pred["R"] = pred["R"].clone()
    pred["R"][0, 0] = pred["R"][0, 0] @ torch.from_numpy(SYMMETRIES[turn])
    sym = torch.zeros(*b["mask"].shape, len(SYMMETRIES), dtype=torch.bool)
    sym[..., 0] = True
    args = (b["T_cam_canon"], b["points"], b["mask"], b["equiv"], LossWeights(chamfer=0.0))
    plain, _, _ = pose_loss(pred, *args, sym=sym)
    sym[0, 0] = torch.from_numpy(flags[0])
    aware, _, _ = pose_loss(pred, *args, sym=sym)
    assert float(plain) > 0.1 and float(aware) == pytest.approx(0.0, abs=1e-5)
