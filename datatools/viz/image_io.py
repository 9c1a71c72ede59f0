"""Writing pictures: RGB arrays to PNG files, optionally palette-compressed for documentation."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from datatools.viz.palette import overlay_colors

__all__ = ["write_png", "resize_to_width"]


def write_png(path: Path | str, rgb: np.ndarray, palette_colors: int = 0) -> Path:
    """Write an ``(H, W, 3)`` uint8 RGB picture as PNG, atomically (temp file + rename).

    Args:
        path: target file (its folder is created).
        palette_colors: 0 for a full-colour PNG; 16..256 for an 8-bit palette PNG, several times
            smaller, for pictures committed to the documentation. The flat colours of the overlays
            (:func:`~datatools.viz.palette.overlay_colors`: classes, map, trajectories, text) keep
            their exact values; the rest (photos, anti-aliased edges, shading) is quantised by
            Pillow's median cut into the remaining palette entries, without dithering.
    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if palette_colors:
        _palette_image(rgb, int(palette_colors)).save(tmp, format="PNG", optimize=True)
    elif not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 6]):
        raise OSError(f"could not write {tmp}")
    os.replace(tmp, path)
    return path


def _palette_image(rgb: np.ndarray, colors: int):
    from PIL import Image

    if not 16 <= colors <= 256:
        raise ValueError(f"palette_colors must be 0 or 16..256, got {colors}")
    keep = overlay_colors()
    code = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2]
    keep_code = (keep[:, 0].astype(np.int64) << 16) | (keep[:, 1].astype(np.int64) << 8) | keep[:, 2]
    present = keep[np.isin(keep_code, code)]
    present_code = keep_code[np.isin(keep_code, code)]
    free = colors - len(present)
    quant = Image.fromarray(rgb, "RGB").quantize(colors=free, method=Image.Quantize.MEDIANCUT,
                                                 dither=Image.Dither.NONE)
    index = np.asarray(quant, np.uint8).copy()
    pal = np.asarray(quant.getpalette()[:3 * free], np.uint8).reshape(-1, 3)
    pal = np.concatenate([pal, np.zeros((free - len(pal), 3), np.uint8)]) if len(pal) < free else pal
    for j, c in enumerate(present_code):
        index[code == c] = free + j
    out = Image.fromarray(index, "P")
    out.putpalette(np.concatenate([pal, present]).reshape(-1).tolist())
    return out


def resize_to_width(rgb: np.ndarray, width: int) -> np.ndarray:
    """Downscale (area averaging) or keep a picture so that it is at most ``width`` pixels wide."""
    h, w = rgb.shape[:2]
    if w <= width:
        return rgb
    return cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
