"""The per-step pose network: image + component clouds -> each component's pose in the manual camera frame.

Variants (`ModelConfig.variant`):
- `ours`: a 3-layer graph transformer over the complete graph of {image node, component nodes} (attention with a
  padding mask), then a 3-layer MLP head per component -> translation + 6-D rotation.
- `mean_max`: the transformer replaced by mean-max pooling of the component features; each component's head input is
  [image vector, pooled components, the component's own vector].
- `no_image`: the transformer over the component nodes only.
- `no_permutation`: the `ours` network; only its training loss differs (no minimisation over permutations).

Geometrically equivalent components have (near) identical clouds, so a permutation-equivariant network would give
them identical poses. As in generative part assembly (Huang et al. 2020) each component gets an instance embedding
of its rank within its equivalence group; the permutation-minimised loss lets the network decide which instance goes
where.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from .encoders import ImageEncoder, PointEncoder

VARIANTS = ("ours", "mean_max", "no_image", "no_permutation")


@dataclass
class ModelConfig:
    variant: str = "ours"
    image_size: int = 128              # square input; other sizes are resized (area) before the encoder
    n_points: int = 512                # points per component cloud
    width_mult: float = 0.5            # MobileNetV2 width multiplier (0.5: the CPU-sized configuration)
    aspp_channels: int = 128           # mean + max of 128 channels = the 256-d image vector
    aspp_rates: tuple[int, ...] = (2, 4, 6)
    output_stride: int = 16
    d_model: int = 256
    sa1: tuple[int, int] = (64, 16)    # PointNet++ level 1: centres, neighbours (a light encoder for CPU)
    sa2: tuple[int, int] = (16, 16)
    point_widths1: tuple[int, ...] = (64, 64, 128)
    point_widths2: tuple[int, ...] = (128, 128, 256)
    point_widths3: tuple[int, ...] = (256, 256)
    point_scale: float = 0.25          # metres that map to unit size inside the point encoder
    n_layers: int = 3
    n_heads: int = 8
    ff_dim: int = 512
    dropout: float = 0.0
    head_hidden: tuple[int, int] = (256, 128)
    max_instances: int = 16            # instance embeddings within an equivalence group
    # two extra input channels holding the pixel's x and y in [-1, 1] (CoordConv, Liu et al. 2018): global
    # mean-max pooling keeps little of where a line is drawn unless the features know their position
    coord_channels: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; one of {VARIANTS}")
        # YAML gives lists; keep tuples so configs compare equal after a round trip
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                setattr(self, f.name, tuple(v))

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        return cls(**d)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Continuous 6-D rotation (Zhou et al. 2019) -> rotation matrix, by Gram-Schmidt; columns are b1, b2, b3."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """Inverse of `rotation_6d_to_matrix` for proper rotations: the first two columns."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def instance_rank(equiv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, C) rank of each component among the valid components of its equivalence group, in slot order."""
    same = (equiv[:, :, None] == equiv[:, None, :]) & mask[:, None, :] & mask[:, :, None]
    earlier = torch.ones(equiv.shape[1], equiv.shape[1], dtype=torch.bool, device=equiv.device).tril(-1)
    return (same & earlier).sum(-1)


def add_coord_channels(image: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) -> (B, 3, H, W): the drawing, then each pixel's x and y in [-1, 1]."""
    B, _, H, W = image.shape
    ys = torch.linspace(-1.0, 1.0, H, dtype=image.dtype, device=image.device)
    xs = torch.linspace(-1.0, 1.0, W, dtype=image.dtype, device=image.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.cat([image, gx.expand(B, 1, H, W), gy.expand(B, 1, H, W)], dim=1)


def _mlp(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class PoseNet(nn.Module):
    """forward(image (B,1,H,W) in [0,1] ink = 1, points (B,C,N,3) canonical, mask (B,C) bool, equiv (B,C) long)
    -> {"t": (B,C,3), "R": (B,C,3,3), "rot6d": (B,C,6)}; padded slots carry the identity pose."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.uses_image = cfg.variant != "no_image"
        if self.uses_image:
            self.image_encoder = ImageEncoder(3 if cfg.coord_channels else 1, cfg.width_mult, cfg.aspp_channels, cfg.aspp_rates, d,
                                              cfg.output_stride)
            # channels-last convolutions: measured about 25% faster on this CPU
            self.image_encoder.to(memory_format=torch.channels_last)
        self.point_encoder = PointEncoder(d, cfg.sa1, cfg.sa2, cfg.point_widths1, cfg.point_widths2,
                                          cfg.point_widths3, cfg.point_scale)
        self.instance_embedding = nn.Embedding(cfg.max_instances, d)
        nn.init.normal_(self.instance_embedding.weight, std=0.5)
        if cfg.variant == "mean_max":
            head_in = 4 * d  # image, mean-max pooled components (2d), own
        else:
            self.type_embedding = nn.Embedding(2, d)  # 0 image node, 1 component node
            layer = nn.TransformerEncoderLayer(d, cfg.n_heads, cfg.ff_dim, cfg.dropout, batch_first=True,
                                               norm_first=True)
            self.transformer = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
            self.final_norm = nn.LayerNorm(d)
            head_in = d
        self.head = _mlp([head_in, *cfg.head_hidden, 9])
        # start at zero translation and the identity rotation
        last = self.head[-1]
        nn.init.normal_(last.weight, std=1e-3)
        with torch.no_grad():
            last.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))

    def forward(self, image: torch.Tensor | None, points: torch.Tensor, mask: torch.Tensor,
                equiv: torch.Tensor, cloud_ids: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """cloud_ids (B, C): components with equal ids carry identical clouds (the views of one division); each
        such cloud is encoded once."""
        B, C, N, _ = points.shape
        mask = mask.bool()
        # encode only the valid clouds: padded ones would pollute normalisation and cost time
        comp = points.new_zeros(B, C, self.cfg.d_model)
        valid = points[mask]
        if cloud_ids is not None:
            uniq, inverse = torch.unique(cloud_ids[mask], return_inverse=True)
            first = torch.full((len(uniq),), len(inverse), dtype=torch.long, device=points.device)
            first.scatter_reduce_(0, inverse, torch.arange(len(inverse), device=points.device), reduce="amin")
            comp[mask] = self.point_encoder(valid[first])[inverse]
        else:
            comp[mask] = self.point_encoder(valid)
        rank = instance_rank(equiv, mask).clamp(max=self.cfg.max_instances - 1)
        comp = comp + self.instance_embedding(rank) * mask[..., None]

        img = None
        if self.uses_image:
            if self.cfg.coord_channels:
                image = add_coord_channels(image)
            img = self.image_encoder(image.contiguous(memory_format=torch.channels_last))
        if self.cfg.variant == "mean_max":
            m = mask[..., None].to(comp.dtype)
            mean = (comp * m).sum(1) / m.sum(1).clamp(min=1.0)
            mx = comp.masked_fill(~mask[..., None], float("-inf")).amax(1)
            mx = torch.where(torch.isfinite(mx), mx, torch.zeros_like(mx))
            ctx = torch.cat([img, mean, mx], dim=-1)[:, None, :].expand(-1, C, -1)
            h = torch.cat([ctx, comp], dim=-1)
        else:
            tokens = comp + self.type_embedding.weight[1]
            pad = ~mask
            if img is not None:
                tokens = torch.cat([(img + self.type_embedding.weight[0])[:, None, :], tokens], dim=1)
                pad = torch.cat([torch.zeros(B, 1, dtype=torch.bool, device=mask.device), pad], dim=1)
            out = self.final_norm(self.transformer(tokens, src_key_padding_mask=pad))
            h = out[:, 1:] if img is not None else out
        y = self.head(h)
        t = y[..., :3]
        rot6d = y[..., 3:]
        R = rotation_6d_to_matrix(rot6d)
        eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
        R = torch.where(mask[..., None, None], R, eye)
        t = t * mask[..., None]
        return {"t": t, "R": R, "rot6d": rot6d}


def build_model(cfg: ModelConfig | dict[str, Any]) -> PoseNet:
    """A PoseNet from a ModelConfig or its dict form."""
    if isinstance(cfg, dict):
        cfg = ModelConfig.from_dict(cfg)
    return PoseNet(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
