"""Test media made by hand: a YUV4MPEG2 (.y4m) writer (the format OpenCV's FFmpeg and
Chromium's fake camera read), and photos fitted into a fixed frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def rgb_to_i420(rgb: np.ndarray) -> bytes:
    """An H x W x 3 uint8 RGB image (H, W even) as I420 planes (BT.601, limited range)."""
    f = rgb.astype(np.float64)
    r, g, b = f[..., 0], f[..., 1], f[..., 2]
    y = 16.0 + 0.257 * r + 0.504 * g + 0.098 * b
    u = 128.0 - 0.148 * r - 0.291 * g + 0.439 * b
    v = 128.0 + 0.439 * r - 0.368 * g - 0.071 * b

    def sub(c):  # 2 x 2 means
        return 0.25 * (c[0::2, 0::2] + c[1::2, 0::2] + c[0::2, 1::2] + c[1::2, 1::2])

    planes = [np.clip(np.rint(p), 0, 255).astype(np.uint8) for p in (y, sub(u), sub(v))]
    return b"".join(p.tobytes() for p in planes)


def write_y4m(path: Path, frames, fps: int) -> int:
    """Writes RGB frames (all the same even size) as a 4:2:0 .y4m; returns the frame count."""
    n = 0
    with open(path, "wb") as out:
        for rgb in frames:
            if n == 0:
                h, w = rgb.shape[:2]
                out.write(f"YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
            out.write(b"FRAME\n")
            out.write(rgb_to_i420(rgb))
            n += 1
    return n


def fit(photo_path: Path, width: int = 640, height: int = 480, *, mirror: bool = False) -> np.ndarray:
    """A photo scaled to fit width x height (aspect kept), centred on grey; mirrored if asked."""
    from PIL import Image, ImageOps

    im = Image.open(photo_path).convert("RGB")
    if mirror:
        im = ImageOps.mirror(im)
    im.thumbnail((width, height))
    canvas = Image.new("RGB", (width, height), (128, 128, 128))
    canvas.paste(im, ((width - im.width) // 2, (height - im.height) // 2))
    return np.asarray(canvas)


def with_noise(rgb: np.ndarray, rng: np.random.Generator, amplitude: int = 2) -> np.ndarray:
    """Sensor-like noise: no two frames of a real camera are byte-identical."""
    noise = rng.integers(-amplitude, amplitude + 1, size=rgb.shape)
    return np.clip(rgb.astype(np.int16) + noise, 0, 255).astype(np.uint8)
