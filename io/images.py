"""Raw image pixels <-> RGB uint8: the encodings of sensor_msgs/Image and foxglove.RawImage.

Every decoded image is RGB uint8 (H, W, 3), whatever the log stored:
- ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``: channels reordered, alpha dropped;
- ``mono8``: the grey value on all three channels; ``mono16``: the full 16-bit range mapped onto
  8 bits (``round(v / 257)``, as image viewers show it), byte order from ``is_bigendian``;
- ``bayer_rggb8``, ``bayer_bggr8``, ``bayer_gbrg8``, ``bayer_grbg8``: demosaiced by OpenCV
  (bilinear). The ROS name lists the 2x2 tile's colours from the top-left pixel, row by row;
  OpenCV names the same tile by the second row's second and third pixels, so ROS ``rggb`` is
  OpenCV ``BayerBG`` (the table below; the tests demosaic a mosaic of a known image with each);
- ``8UC1`` and ``8UC3`` are read as ``mono8`` and ``bgr8`` (OpenCV's channel order).
Rows may be padded: ``step`` is the row length in bytes (>= width * bytes per pixel).

Encoding (the simulator's raw output and tests) is the inverse: mono from OpenCV's RGB -> grey
(``mono16`` scaled by 257, so it decodes back exactly), Bayer by keeping each pixel's own
colour of the tile.
"""

from __future__ import annotations

import cv2
import numpy as np

# encoding -> (channels, bytes per channel)
_LAYOUT: dict[str, tuple[int, int]] = {
    "rgb8": (3, 1), "bgr8": (3, 1), "rgba8": (4, 1), "bgra8": (4, 1), "mono8": (1, 1),
    "mono16": (1, 2), "bayer_rggb8": (1, 1), "bayer_bggr8": (1, 1), "bayer_gbrg8": (1, 1),
    "bayer_grbg8": (1, 1),
}
_ALIASES = {"8UC1": "mono8", "8UC3": "bgr8"}

# ROS Bayer pattern -> OpenCV demosaic code (see the module docstring for the naming)
_BAYER_TO_CV = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
# ROS Bayer pattern -> RGB channel index of the tile's pixels (0, 0), (0, 1), (1, 0), (1, 1)
_BAYER_TILE = {
    "bayer_rggb8": (0, 1, 1, 2),
    "bayer_bggr8": (2, 1, 1, 0),
    "bayer_gbrg8": (1, 2, 0, 1),
    "bayer_grbg8": (1, 0, 2, 1),
}

RAW_ENCODINGS: tuple[str, ...] = tuple(_LAYOUT)
DECODABLE_ENCODINGS: tuple[str, ...] = RAW_ENCODINGS + tuple(_ALIASES)


def unsupported(encoding: str) -> str:
    """The message for an encoding we cannot read: names it and the supported list."""
    return (f"unsupported image encoding {encoding!r} (supported: "
            f"{', '.join(DECODABLE_ENCODINGS)})")


def raw_to_rgb(data: bytes | bytearray | memoryview | np.ndarray, width: int, height: int,
               step: int, encoding: str, is_bigendian: bool = False) -> np.ndarray:
    """RGB uint8 (H, W, 3) from raw image bytes; ValueError (one line) when the encoding is
    unknown or the data does not hold ``height`` rows of ``step`` bytes.

    step: bytes per row; 0 means unpadded (width * bytes per pixel).
    """
    enc = _ALIASES.get(encoding, encoding)
    if enc not in _LAYOUT:
        raise ValueError(unsupported(encoding))
    ch, depth = _LAYOUT[enc]
    w, h, row = int(width), int(height), int(width) * ch * depth
    step = int(step) or row
    if w <= 0 or h <= 0:
        raise ValueError(f"{encoding} image must have width and height > 0, got {w}x{h}")
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1)
    if step < row:
        raise ValueError(f"{encoding} image: step {step} bytes is shorter than a row of {w} "
                         f"pixels ({row} bytes)")
    if buf.size < h * step:
        raise ValueError(f"{encoding} image data has {buf.size} bytes, expected {h} rows of "
                         f"{step} bytes for {w}x{h}")
    rows = np.ascontiguousarray(buf[:h * step].reshape(h, step)[:, :row])
    if depth == 2:
        grey16 = rows.view(">u2" if is_bigendian else "<u2").astype(np.uint32)
        grey = ((grey16 + 128) // 257).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    if enc in _BAYER_TO_CV:
        return cv2.cvtColor(rows, _BAYER_TO_CV[enc])
    img = rows.reshape(h, w, ch)
    if enc == "bgr8":
        img = img[:, :, ::-1]
    elif enc == "rgba8":
        img = img[:, :, :3]
    elif enc == "bgra8":
        img = img[:, :, 2::-1]
    elif ch == 1:
        img = np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


def rgb_to_raw(image: np.ndarray, encoding: str) -> tuple[bytes, int]:
    """(data, step) for an RGB uint8 (H, W, 3) image in one of :data:`RAW_ENCODINGS`
    (little-endian, unpadded rows); ValueError for another encoding."""
    if encoding not in _LAYOUT:
        raise ValueError(f"cannot write image encoding {encoding!r} (supported: "
                         f"{', '.join(RAW_ENCODINGS)})")
    img = np.ascontiguousarray(image)
    h, w = img.shape[:2]
    if encoding == "rgb8":
        out = img
    elif encoding == "bgr8":
        out = img[:, :, ::-1]
    elif encoding == "rgba8":
        out = np.concatenate([img, np.full((h, w, 1), 255, np.uint8)], axis=2)
    elif encoding == "bgra8":
        out = np.concatenate([img[:, :, ::-1], np.full((h, w, 1), 255, np.uint8)], axis=2)
    elif encoding in ("mono8", "mono16"):
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        out = grey if encoding == "mono8" else (grey.astype("<u2") * 257).astype("<u2")
    else:
        out = np.empty((h, w), np.uint8)
        for k, c in enumerate(_BAYER_TILE[encoding]):
            i, j = divmod(k, 2)
            out[i::2, j::2] = img[i::2, j::2, c]
    out = np.ascontiguousarray(out)
    return out.tobytes(), int(out.nbytes // h)
