"""Set-of-Marks scene image: a number on each detected part, as the manual planner's VLM prompt expects.

White digits on a black box at an interior point of each part's mask (the point farthest from the mask border,
so the mark lands on the part even for L-shaped or partly hidden ones). Unknown objects get a grey '?' box.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

FONT_SCALE = 0.6
THICKNESS = 2


def mark_anchor(mask: np.ndarray) -> tuple[int, int] | None:
    """(u, v) of the mask's most interior pixel, or None for an empty mask."""
    import cv2

    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    pad = 4
    crop = np.pad(mask[y0:y1, x0:x1].astype(np.uint8), pad)
    # close small holes (depth dropouts) so the anchor is not pushed around by them; keep the frame empty, since
    # the distance transform measures to zero pixels only
    crop = cv2.morphologyEx(crop, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    crop[:pad], crop[-pad:], crop[:, :pad], crop[:, -pad:] = 0, 0, 0, 0
    crop &= np.pad(cv2.dilate(mask[y0:y1, x0:x1].astype(np.uint8), np.ones((5, 5), np.uint8)), pad)
    dist = cv2.distanceTransform(crop, cv2.DIST_L2, 5)
    # on a long thin part the whole medial line is about as deep: take its point nearest the mask's centre
    vv, uu = np.nonzero(dist >= 0.8 * dist.max())
    cv_, cu = np.mean(ys) - y0 + pad, np.mean(xs) - x0 + pad
    k = int(np.argmin((vv - cv_) ** 2 + (uu - cu) ** 2))
    return int(uu[k] + x0 - pad), int(vv[k] + y0 - pad)


def draw_mark(img: np.ndarray, text: str, uv: tuple[int, int], box_color: tuple[int, int, int] = (0, 0, 0),
              text_color: tuple[int, int, int] = (255, 255, 255)) -> None:
    """A filled box with centred text at uv, kept inside the image (in place)."""
    import cv2

    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, FONT_SCALE, THICKNESS)
    pad = 3
    h, w = img.shape[:2]
    x0 = int(np.clip(uv[0] - tw // 2 - pad, 0, max(w - tw - 2 * pad, 0)))
    y0 = int(np.clip(uv[1] - th // 2 - pad, 0, max(h - th - base - 2 * pad, 0)))
    cv2.rectangle(img, (x0, y0), (x0 + tw + 2 * pad, y0 + th + base + 2 * pad), box_color, thickness=-1)
    cv2.putText(img, text, (x0 + pad, y0 + pad + th), cv2.FONT_HERSHEY_SIMPLEX, FONT_SCALE, text_color, THICKNESS,
                cv2.LINE_AA)


def labeled_image(rgb: np.ndarray, marks: Iterable[tuple[int, np.ndarray, bool]], outline: bool = True
                  ) -> np.ndarray:
    """Copy of `rgb` (H, W, 3 uint8) with a mark per (label, mask, is_part); parts also get a thin outline."""
    import cv2

    out = np.ascontiguousarray(np.asarray(rgb, np.uint8)[..., :3]).copy()
    marks = list(marks)
    if outline:
        for _label, mask, is_part in marks:
            if not is_part or not mask.any():
                continue
            m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(out, contours, -1, (255, 255, 255), 1)
    for label, mask, is_part in marks:
        uv = mark_anchor(mask)
        if uv is None:
            continue
        if is_part:
            draw_mark(out, str(label), uv)
        else:
            draw_mark(out, "?", uv, box_color=(90, 90, 90))
    return out
