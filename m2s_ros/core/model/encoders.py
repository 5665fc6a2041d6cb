"""Encoders of the per-step pose estimator, in plain PyTorch (no torchvision, no CUDA extensions).

- `ImageEncoder`: the DeepLabV3+ encoder (MobileNetV2 backbone with output stride 16, then atrous spatial pyramid
  pooling with depthwise-separable atrous convolutions, as DeepLabV3+ does) on the grey line drawing, mean-max
  pooled over height x width to one vector.
- `PointEncoder`: a PointNet++ set-abstraction encoder (farthest-point sampling, k-nearest-neighbour grouping, shared
  MLPs, max pooling; two local levels and one global level) giving one vector per point cloud.
"""
from __future__ import annotations

import torch
from torch import nn


def _make_divisible(v: float, divisor: int = 8) -> int:
    """Channel rounding as in MobileNetV2 (keeps channel counts multiples of 8)."""
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class ConvBNReLU(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1, dilation: int = 1):
        pad = (kernel - 1) // 2 * dilation
        super().__init__(
            nn.Conv2d(cin, cout, kernel, stride, pad, dilation=dilation, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU6(inplace=True),
        )


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expand, 3x3 depthwise (optionally dilated), 1x1 linear projection."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int, dilation: int = 1):
        super().__init__()
        hidden = int(round(cin * expand))
        self.use_res = stride == 1 and cin == cout
        layers: list[nn.Module] = []
        if expand != 1:
            layers.append(ConvBNReLU(cin, hidden, kernel=1))
        layers += [
            ConvBNReLU(hidden, hidden, stride=stride, groups=hidden, dilation=dilation),
            nn.Conv2d(hidden, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
        ]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x) if self.use_res else self.conv(x)


# (expansion t, channels c, repeats n, stride s) of MobileNetV2 (Sandler et al. 2018, table 2)
_MBV2_SETTINGS = [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2),
                  (6, 320, 1, 1)]


class MobileNetV2Backbone(nn.Module):
    """MobileNetV2 features (without the final 1x1 to 1280) with output stride 16 or 32.

    For output stride 16 the last stride-2 stage runs at stride 1 with dilation 2, as DeepLabV3+ does.
    """

    def __init__(self, in_channels: int = 1, width_mult: float = 1.0, output_stride: int = 16):
        super().__init__()
        if output_stride not in (16, 32):
            raise ValueError("output_stride must be 16 or 32")
        cin = _make_divisible(32 * width_mult)
        layers: list[nn.Module] = [ConvBNReLU(in_channels, cin, stride=2)]
        current_stride, dilation = 2, 1
        for t, c, n, s in _MBV2_SETTINGS:
            cout = _make_divisible(c * width_mult)
            for i in range(n):
                stride = s if i == 0 else 1
                if stride == 2 and current_stride * 2 > output_stride:
                    # keep resolution, enlarge the receptive field instead
                    dilation *= 2
                    stride = 1
                elif stride == 2:
                    current_stride *= 2
                layers.append(InvertedResidual(cin, cout, stride, t, dilation=dilation if stride == 1 else 1))
                cin = cout
        self.features = nn.Sequential(*layers)
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


class SeparableAtrous(nn.Sequential):
    """Depthwise 3x3 atrous convolution followed by a pointwise 1x1 (DeepLabV3+'s separable ASPP branch)."""

    def __init__(self, cin: int, cout: int, rate: int):
        super().__init__(
            nn.Conv2d(cin, cin, 3, padding=rate, dilation=rate, groups=cin, bias=False),
            nn.BatchNorm2d(cin),
            nn.ReLU(inplace=True),
            nn.Conv2d(cin, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1x1 branch, separable atrous branches, image-pooling branch, 1x1 fuse."""

    def __init__(self, cin: int, cout: int, rates: tuple[int, ...] = (2, 4, 6)):
        super().__init__()
        self.branches = nn.ModuleList(
            [nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))]
            + [SeparableAtrous(cin, cout, r) for r in rates]
        )
        # image-level branch without BatchNorm: it sees one value per channel and image
        self.pool_branch = nn.Sequential(nn.Conv2d(cin, cout, 1), nn.ReLU(inplace=True))
        self.project = nn.Sequential(
            nn.Conv2d(cout * (len(rates) + 2), cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = [b(x) for b in self.branches]
        pooled = self.pool_branch(x.mean(dim=(2, 3), keepdim=True))
        outs.append(pooled.expand(-1, -1, x.shape[2], x.shape[3]))
        return self.project(torch.cat(outs, dim=1))


class ImageEncoder(nn.Module):
    """Line drawing (B, 1, H, W) in [0, 1], ink = 1 -> (B, out_dim) via MobileNetV2 + ASPP + mean-max pooling."""

    def __init__(self, in_channels: int = 1, width_mult: float = 1.0, aspp_channels: int = 128,
                 aspp_rates: tuple[int, ...] = (2, 4, 6), out_dim: int = 256, output_stride: int = 16):
        super().__init__()
        self.backbone = MobileNetV2Backbone(in_channels, width_mult, output_stride)
        self.aspp = ASPP(self.backbone.out_channels, aspp_channels, tuple(aspp_rates))
        # mean and max over H x W concatenated; a linear map only when the sizes differ
        self.proj = nn.Identity() if 2 * aspp_channels == out_dim else nn.Linear(2 * aspp_channels, out_dim)
        self.out_dim = out_dim

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        f = self.aspp(self.backbone(image))
        pooled = torch.cat([f.mean(dim=(2, 3)), f.amax(dim=(2, 3))], dim=1)
        return self.proj(pooled)


# ---------------------------------------------------------------------------------------------------------------
# PointNet++


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, n_samples: int) -> torch.Tensor:
    """Indices (B, n_samples) of farthest-point samples of clouds (B, N, 3), starting from the point farthest from
    the centroid so the result is deterministic and independent of point order up to ties."""
    B, N, _ = xyz.shape
    n_samples = min(n_samples, N)
    idx = torch.zeros(B, n_samples, dtype=torch.long, device=xyz.device)
    centroid = xyz.mean(dim=1, keepdim=True)
    farthest = ((xyz - centroid) ** 2).sum(-1).argmax(dim=1)
    dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
    batch = torch.arange(B, device=xyz.device)
    for i in range(n_samples):
        idx[:, i] = farthest
        d = ((xyz - xyz[batch, farthest][:, None, :]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        farthest = dist.argmax(dim=1)
    return idx


@torch.no_grad()
def knn_group(centres: torch.Tensor, xyz: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, S, k) of the k nearest points of xyz (B, N, 3) to each centre (B, S, 3)."""
    d = torch.cdist(centres, xyz)
    return d.topk(min(k, xyz.shape[1]), dim=-1, largest=False).indices


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, ...) -> (B, ..., C)."""
    B = x.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


class _PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm over every point of every group: features are the last axis of (..., C)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return super().forward(x.reshape(-1, shape[-1])).reshape(shape)


def _shared_mlp(widths: list[int]) -> nn.Sequential:
    # BatchNorm rather than LayerNorm: measured about 2x cheaper here on the grouped point tensors
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(a, b), _PointBatchNorm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """One PointNet++ set-abstraction level: FPS centres, kNN groups, shared MLP on (relative xyz, feature), max."""

    def __init__(self, n_centres: int, k: int, in_features: int, widths: list[int]):
        super().__init__()
        self.n_centres, self.k = n_centres, k
        self.mlp = _shared_mlp([in_features + 3] + list(widths))
        self.out_features = widths[-1]

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        centre_idx = farthest_point_sample(xyz, self.n_centres)
        centres = _gather(xyz, centre_idx)
        group_idx = knn_group(centres, xyz, self.k)
        rel = _gather(xyz, group_idx) - centres[:, :, None, :]
        x = rel if feats is None else torch.cat([rel, _gather(feats, group_idx)], dim=-1)
        return centres, self.mlp(x).amax(dim=2)


class PointEncoder(nn.Module):
    """PointNet++ (single-scale grouping) encoder: clouds (M, N, 3) -> (M, out_dim).

    Clouds are expected centred and PCA-canonicalised; coordinates are divided by `scale` (metres) so that typical
    furniture parts span about unit size.
    """

    def __init__(self, out_dim: int = 256, sa1: tuple[int, int] = (64, 16), sa2: tuple[int, int] = (16, 16),
                 widths1: tuple[int, ...] = (64, 64, 128), widths2: tuple[int, ...] = (128, 128, 256),
                 widths3: tuple[int, ...] = (256, 256), scale: float = 0.25):
        super().__init__()
        self.scale = scale
        self.sa1 = SetAbstraction(sa1[0], sa1[1], 0, list(widths1))
        self.sa2 = SetAbstraction(sa2[0], sa2[1], self.sa1.out_features, list(widths2))
        self.global_mlp = _shared_mlp([self.sa2.out_features + 3] + list(widths3))
        self.out = nn.Linear(widths3[-1], out_dim)
        self.out_dim = out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz = points / self.scale
        xyz1, f1 = self.sa1(xyz, None)
        xyz2, f2 = self.sa2(xyz1, f1)
        g = self.global_mlp(torch.cat([xyz2, f2], dim=-1)).amax(dim=1)
        return self.out(g)
