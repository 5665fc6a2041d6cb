"""Set-of-Marks: draw each part's number on the pre-assembly scene image, and a stand-in scene for items that
only come as meshes (IKEA-Manual has no photographs of the parts laid out).

Marks are white digits on black boxes at each part's mask centre; when the centroid falls outside a concave mask,
the mask pixel farthest from its border is used instead so the number sits on the part it names.
"""
from __future__ import annotations

import logging
from typing import Mapping

import cv2
import numpy as np

from .shape import read_obj

log = logging.getLogger(__name__)


def mark_anchor(mask: np.ndarray) -> tuple[int, int] | None:
    """(x, y) pixel for a part's number, or None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    cx, cy = int(round(xs.mean())), int(round(ys.mean()))
    if mask[cy, cx]:
        return cx, cy
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    y, x = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(x), int(y)


def draw_marks(image: np.ndarray, masks: Mapping[int, np.ndarray], *, scale: float | None = None) -> np.ndarray:
    """Copy of ``image`` (H, W, 3 uint8) with every label of ``masks`` (label -> bool H x W) drawn on its part."""
    out = np.ascontiguousarray(image.copy())
    h, w = out.shape[:2]
    s = scale or max(0.5, min(h, w) / 500.0)
    thick = max(1, int(round(2 * s)))
    for label in sorted(masks):
        anchor = mark_anchor(masks[label])
        if anchor is None:
            log.warning("part %s has an empty mask; no mark drawn", label)
            continue
        text = str(label)
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, s, thick)
        pad = max(2, int(4 * s))
        x0 = int(np.clip(anchor[0] - tw // 2 - pad, 0, w - tw - 2 * pad))
        y0 = int(np.clip(anchor[1] - th // 2 - pad, 0, h - th - 2 * pad - base))
        cv2.rectangle(out, (x0, y0), (x0 + tw + 2 * pad, y0 + th + 2 * pad + base), (0, 0, 0), thickness=-1)
        cv2.putText(out, text, (x0 + pad, y0 + pad + th), cv2.FONT_HERSHEY_SIMPLEX, s, (255, 255, 255), thick,
                    cv2.LINE_AA)
    return out


def _render_part(v: np.ndarray, t: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Shaded orthographic view of one mesh along its smallest principal axis, fitted into size x size."""
    c = v - v.mean(axis=0)
    _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 5000)], full_matrices=False)
    # A slight tilt shows some depth instead of a flat silhouette.
    tilt = cv2.Rodrigues(np.array([0.35, -0.45, 0.0]))[0]
    p = c @ vt.T @ tilt.T
    span = float(max(np.ptp(p[:, 0]), np.ptp(p[:, 1]), 1e-9))
    xy = (p[:, :2] - p[:, :2].min(axis=0)) / span * (size * 0.85) + size * 0.075
    xy[:, 1] = size - xy[:, 1]
    tri = xy[t]
    n = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    shade = (70 + 120 * np.abs(n @ np.array([0.3, -0.4, 0.87]))).astype(int)
    order = np.argsort(p[t].mean(axis=1)[:, 2])  # painter's order: far first
    img = np.full((size, size, 3), 255, np.uint8)
    mask = np.zeros((size, size), np.uint8)
    pts = np.round(tri * 4).astype(np.int32)  # 2 bits of sub-pixel precision
    for k in range(len(pts)):  # one call per facet: fillPoly of overlapping polygons leaves even-odd holes
        cv2.fillConvexPoly(mask, pts[k], 1, lineType=cv2.LINE_8, shift=2)
    img[mask.astype(bool)] = (120, 120, 120)  # base tone under the facets hides seams between triangles
    for k in order:
        g = int(shade[k])
        cv2.fillConvexPoly(img, pts[k], (g, g, g), lineType=cv2.LINE_8, shift=2)
    # outline so that thin parts stay visible against the white table
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, contours, -1, (40, 40, 40), 1)
    return img, mask.astype(bool)


def render_scene(mesh_paths: Mapping[int, str | None], *, cell: int = 220, cols: int | None = None
                 ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """A stand-in pre-assembly scene: every part drawn in its own grid cell, plus each part's mask.

    A part whose mesh is absent is drawn as a grey placeholder box so that its number still appears.
    """
    ids = sorted(mesh_paths)
    cols = cols or int(np.ceil(np.sqrt(len(ids))))
    rows = int(np.ceil(len(ids) / cols))
    img = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    masks: dict[int, np.ndarray] = {}
    for k, pid in enumerate(ids):
        r, c = divmod(k, cols)
        y0, x0 = r * cell, c * cell
        m = np.zeros(img.shape[:2], bool)
        path = mesh_paths[pid]
        if path:
            v, t = read_obj(path)
            if len(t) > 60000:
                t = t[np.random.default_rng(0).choice(len(t), 60000, replace=False)]
            part_img, part_mask = _render_part(v, t, cell)
            img[y0:y0 + cell, x0:x0 + cell][part_mask] = part_img[part_mask]
            m[y0:y0 + cell, x0:x0 + cell] = part_mask
        else:
            cv2.rectangle(img, (x0 + cell // 4, y0 + cell // 4), (x0 + 3 * cell // 4, y0 + 3 * cell // 4),
                          (170, 170, 170), -1)
            m[y0 + cell // 4:y0 + 3 * cell // 4, x0 + cell // 4:x0 + 3 * cell // 4] = True
        masks[pid] = m
    return img, masks


def png_bytes(image: np.ndarray) -> bytes:
    """RGB uint8 image -> PNG bytes."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def read_png(data: bytes | str) -> np.ndarray:
    """PNG bytes or a file path -> RGB uint8 image."""
    if isinstance(data, str):
        img = cv2.imread(data, cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(data)
    else:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


__all__ = ["mark_anchor", "draw_marks", "render_scene", "png_bytes", "read_png"]
