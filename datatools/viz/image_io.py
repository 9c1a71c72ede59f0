"""Writing pictures: RGB arrays to PNG files, optionally palette-compressed for documentation."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

__all__ = ["write_png", "resize_to_width"]


def write_png(path: Path | str, rgb: np.ndarray, palette_colors: int = 0) -> Path:
    """Write an ``(H, W, 3)`` uint8 RGB picture as PNG, atomically (temp file + rename).

    Args:
        path: target file (its folder is created).
        palette_colors: 0 for a full-colour PNG; 2..256 to quantise to that many colours
            (Pillow's median cut, no dithering) and write an 8-bit palette PNG, several times
            smaller, for pictures committed to the documentation.
    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if palette_colors:
        from PIL import Image

        img = Image.fromarray(rgb, "RGB").quantize(colors=int(palette_colors), method=Image.Quantize.MEDIANCUT,
                                                   dither=Image.Dither.NONE)
        img.save(tmp, format="PNG", optimize=True)
    elif not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 6]):
        raise OSError(f"could not write {tmp}")
    os.replace(tmp, path)
    return path


def resize_to_width(rgb: np.ndarray, width: int) -> np.ndarray:
    """Downscale (area averaging) or keep a picture so that it is at most ``width`` pixels wide."""
    h, w = rgb.shape[:2]
    if w <= width:
        return rgb
    return cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
