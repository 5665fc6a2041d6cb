"""sensor_msgs/Image payloads <-> numpy, without importing ROS (the node passes the message fields)."""
from __future__ import annotations

import numpy as np

_DTYPES = {
    "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
    "mono8": (np.uint8, 1), "32FC1": (np.float32, 1), "16UC1": (np.uint16, 1), "32SC1": (np.int32, 1),
}


class ImageFormatError(ValueError):
    """An image this node cannot read (encoding, size or step)."""


def decode(encoding: str, height: int, width: int, step: int, data: bytes, is_bigendian: bool = False
           ) -> np.ndarray:
    """(H, W) or (H, W, C) array of an Image message's fields."""
    if encoding not in _DTYPES:
        raise ImageFormatError(f"unsupported image encoding {encoding!r}")
    dtype, ch = _DTYPES[encoding]
    dt = np.dtype(dtype).newbyteorder(">" if is_bigendian else "<")
    row = width * ch * dt.itemsize
    if step < row or len(data) < step * height:
        raise ImageFormatError(f"{encoding} {width}x{height}: step {step} / {len(data)} bytes do not fit")
    buf = np.frombuffer(bytes(data), np.uint8, count=step * height).reshape(height, step)[:, :row]
    arr = np.ascontiguousarray(buf).view(dt).reshape(height, width, ch) if ch > 1 else \
        np.ascontiguousarray(buf).view(dt).reshape(height, width)
    return arr.astype(arr.dtype.newbyteorder("="), copy=False)


def to_rgb(encoding: str, arr: np.ndarray) -> np.ndarray:
    """uint8 RGB (H, W, 3) from a decoded colour or mono image."""
    if encoding == "rgb8":
        return arr
    if encoding == "bgr8":
        return arr[:, :, ::-1]
    if encoding == "rgba8":
        return arr[:, :, :3]
    if encoding == "bgra8":
        return arr[:, :, 2::-1]
    if encoding == "mono8":
        return np.repeat(arr[:, :, None], 3, axis=2)
    raise ImageFormatError(f"not a colour image: {encoding!r}")


def to_metres(encoding: str, arr: np.ndarray) -> np.ndarray:
    """float32 depth in metres (0 = no return) from 32FC1 metres or 16UC1 millimetres (RealSense raw)."""
    if encoding == "32FC1":
        d = arr.astype(np.float32, copy=True)
    elif encoding == "16UC1":
        d = arr.astype(np.float32) * 1e-3
    else:
        raise ImageFormatError(f"not a depth image: {encoding!r}")
    d[~np.isfinite(d)] = 0.0
    return d
