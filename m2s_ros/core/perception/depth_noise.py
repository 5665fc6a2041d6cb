"""A depth noise model like an Intel RealSense D435's, applied to an ideal rendered depth image.

What it reproduces (Intel's "Depth camera tuning" white paper and measured D435 behaviour):
- axial noise that grows with the square of the distance: RMS = z^2 * subpixel / (focal_px * baseline);
- disparity quantisation (the stereo matcher works in 1/32 sub-pixel steps);
- holes (0 = no return) at depth discontinuities, where the stereo pair sees different surfaces, widest on the
  side the projector shadows; and a sparse random dropout;
- no return beyond the working range.
The result is float32 metres with 0 for invalid pixels, as the RealSense ROS driver publishes (after /1000).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class D435Noise:
    baseline_m: float = 0.050  # D435 stereo baseline
    subpixel: float = 0.08  # RMS disparity error in pixels (Intel: 0.05-0.1 typical)
    disparity_step: float = 1.0 / 32.0  # sub-pixel quantisation of the matcher
    edge_jump_m: float = 0.015  # a neighbour this much farther marks a depth discontinuity
    edge_width_px: int = 2  # hole band width at discontinuities
    edge_hole_prob: float = 0.7  # chance a pixel in the band is dropped
    shadow_width_px: int = 4  # extra band on the left of a foreground edge (projector to the right of the left IR)
    dropout_prob: float = 0.003  # isolated random holes
    min_range_m: float = 0.11
    max_range_m: float = 3.0


def depth_sigma(z: np.ndarray, focal_px: float, noise: D435Noise | None = None) -> np.ndarray:
    """RMS axial noise (metres) at depth z for the model's baseline and sub-pixel accuracy."""
    noise = noise or D435Noise()
    z = np.asarray(z, float)
    return z * z * noise.subpixel / (focal_px * noise.baseline_m)


def apply_depth_noise(
    depth: np.ndarray, K: np.ndarray, rng: np.random.Generator, noise: D435Noise | None = None
) -> np.ndarray:
    """Noisy copy of an ideal depth image (metres, 0 = invalid); deterministic for a given rng state."""
    noise = noise or D435Noise()
    z = np.asarray(depth, np.float64).copy()
    valid = np.isfinite(z) & (z > 0)
    z[~valid] = 0.0
    f = float(K[0, 0])
    fb = f * noise.baseline_m
    # work in disparity (pixels), where the stereo matcher's error is roughly constant
    disp = np.zeros_like(z)
    disp[valid] = fb / z[valid]
    disp[valid] += rng.normal(0.0, noise.subpixel, size=int(valid.sum()))
    if noise.disparity_step > 0:
        disp = np.round(disp / noise.disparity_step) * noise.disparity_step
    out = np.zeros_like(z)
    ok = valid & (disp > 1e-6)
    out[ok] = fb / disp[ok]

    holes = _edge_holes(z, valid, noise, rng)
    holes |= rng.random(z.shape) < noise.dropout_prob
    holes |= (out < noise.min_range_m) | (out > noise.max_range_m)
    out[holes | ~ok] = 0.0
    return out.astype(np.float32)


def _edge_holes(z: np.ndarray, valid: np.ndarray, noise: D435Noise, rng: np.random.Generator) -> np.ndarray:
    """Pixels lost at depth discontinuities: a band on both sides plus a projector shadow behind the edge."""
    h, w = z.shape
    big = np.where(valid, z, 1e3)
    edge = np.zeros((h, w), bool)
    # horizontal and vertical neighbour jumps
    dx = np.abs(big[:, 1:] - big[:, :-1]) > noise.edge_jump_m
    dy = np.abs(big[1:, :] - big[:-1, :]) > noise.edge_jump_m
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    band = _dilate(edge, noise.edge_width_px)
    holes = band & (rng.random((h, w)) < noise.edge_hole_prob)
    if noise.shadow_width_px > 0:
        # background pixels just left of a foreground edge are seen by one imager only
        fg_right = np.zeros((h, w), bool)
        fg_right[:, :-1] = (big[:, :-1] - big[:, 1:]) > noise.edge_jump_m  # right neighbour is nearer
        shadow = np.zeros((h, w), bool)
        for k in range(noise.shadow_width_px):
            shadow[:, : w - k] |= fg_right[:, k:]
        holes |= shadow & (rng.random((h, w)) < 0.9)
    return holes


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    if r <= 0:
        return mask
    import cv2

    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k) > 0
