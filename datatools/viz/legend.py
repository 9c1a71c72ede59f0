"""Text, legends and panel layout for the pictures (OpenCV's Hershey font, RGB images)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from datatools.viz.palette import BACKGROUND, FOREGROUND

__all__ = ["FONT", "TITLE_HEIGHT", "put_text", "text_size", "legend_panel", "colorbar_panel", "titled", "hstack", "vstack", "grid"]

FONT = cv2.FONT_HERSHEY_SIMPLEX
TITLE_HEIGHT = 26
"""Height in pixels of the strip :func:`titled` adds above a picture."""
_ROW = 18  # legend row height, pixels


def text_size(text: str, scale: float = 0.45, thickness: int = 1) -> tuple[int, int]:
    """``(width, height)`` in pixels of ``text`` drawn by :func:`put_text` (height above the baseline)."""
    (w, h), _ = cv2.getTextSize(text, FONT, scale, thickness)
    return w, h


def put_text(img: np.ndarray, text: str, org: tuple[int, int], color: Sequence[int] = FOREGROUND,
             scale: float = 0.45, thickness: int = 1, anchor: str = "left") -> None:
    """Draw ``text`` with its baseline at ``org = (u, v)`` pixels, in place.

    ``anchor`` ``left`` / ``center`` / ``right`` places ``org`` at the start, middle or end of the text.
    A dark outline keeps it readable on any colour.
    """
    w, _ = text_size(text, scale, thickness)
    u = org[0] - (w // 2 if anchor == "center" else w if anchor == "right" else 0)
    pos = (int(u), int(org[1]))
    cv2.putText(img, text, pos, FONT, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(img, text, pos, FONT, scale, tuple(int(c) for c in color), thickness, cv2.LINE_AA)


def legend_panel(rows: Sequence[tuple[str, Sequence[int]]], height: int | None = None, title: str = "",
                 width: int | None = None, marker: str = "box") -> np.ndarray:
    """A legend: one colour swatch and one line of text per row, top to bottom.

    Args:
        rows: ``(text, rgb)`` pairs.
        height: panel height in pixels, by default just tall enough for every row (rows that do
            not fit are dropped, with a note).
        title: optional first line.
        width: panel width; by default just wide enough for the longest row.
        marker: ``box`` (filled square) or ``line`` (a short thick line) for every swatch.
    Returns:
        ``(height, width, 3)`` uint8 RGB.
    """
    longest = max([text_size(t)[0] for t, _ in rows] + [text_size(title, 0.5)[0] if title else 0])
    width = width or longest + 44
    height = height or 20 + (_ROW + 4 if title else 0) + _ROW * len(rows) - 8
    panel = np.empty((height, width, 3), np.uint8)
    panel[:] = BACKGROUND
    v = 20
    if title:
        put_text(panel, title, (8, v), scale=0.5)
        v += _ROW + 4
    fit = max(0, (height - v - 6) // _ROW + 1)
    for text, color in rows[:fit]:
        c = tuple(int(x) for x in color)
        if marker == "line":
            cv2.line(panel, (8, v - 5), (26, v - 5), c, 3, cv2.LINE_AA)
        else:
            cv2.rectangle(panel, (8, v - 12), (24, v + 2), c, -1)
            cv2.rectangle(panel, (8, v - 12), (24, v + 2), (90, 90, 90), 1)
        put_text(panel, text, (32, v))
        v += _ROW
    if len(rows) > fit and fit > 0:
        put_text(panel, f"(+{len(rows) - fit} more)", (8, height - 6))
    return panel


def colorbar_panel(colors: np.ndarray, value_range: tuple[float, float], title: str, unit: str = "m",
                   height: int = 200, width: int = 150) -> np.ndarray:
    """A vertical colour bar (top = high values) with its end values and ``title``.

    Args:
        colors: ``(256, 3)`` uint8 RGB, colour of values from ``value_range[0]`` to ``value_range[1]``.
    Returns:
        ``(height, width, 3)`` uint8 RGB.
    """
    panel = np.empty((height, width, 3), np.uint8)
    panel[:] = BACKGROUND
    put_text(panel, title, (8, 20), scale=0.5)
    top, bottom = 34, height - 12
    ramp = np.asarray(colors, np.uint8)[np.linspace(255, 0, bottom - top).astype(int)]
    panel[top:bottom, 10:28] = ramp[:, None, :]
    put_text(panel, f"{value_range[1]:g} {unit}", (34, top + 10), scale=0.42)
    put_text(panel, f"{value_range[0]:g} {unit}", (34, bottom), scale=0.42)
    return panel


def titled(img: np.ndarray, title: str, scale: float = 0.55) -> np.ndarray:
    """``img`` with a strip of title text above it (same width)."""
    strip = np.empty((TITLE_HEIGHT, img.shape[1], 3), np.uint8)
    strip[:] = BACKGROUND
    put_text(strip, title, (6, 19), scale=scale)
    return np.concatenate([strip, img], axis=0)


def _pad_to(img: np.ndarray, height: int | None = None, width: int | None = None) -> np.ndarray:
    h, w = img.shape[:2]
    out = np.empty((height or h, width or w, 3), np.uint8)
    out[:] = BACKGROUND
    out[:h, :w] = img
    return out


def _stack(images: Sequence[np.ndarray], axis: int, gap: int) -> np.ndarray:
    """Images along ``axis`` (1: side by side, top-aligned; 0: top to bottom, left-aligned), each
    padded to the largest extent across that axis, ``gap`` pixels apart."""
    across = 1 - axis
    size = max(i.shape[across] for i in images)
    pad = {"height": size} if axis == 1 else {"width": size}
    gap_shape = (size, gap, 3) if axis == 1 else (gap, size, 3)
    parts: list[np.ndarray] = []
    for i, img in enumerate(images):
        if i:
            parts.append(_pad_to(np.zeros(gap_shape, np.uint8)))
        parts.append(_pad_to(img, **pad))
    return np.concatenate(parts, axis=axis)


def hstack(images: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
    """Images side by side, top-aligned, padded to the tallest, ``gap`` pixels apart."""
    return _stack(images, 1, gap)


def vstack(images: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
    """Images top to bottom, left-aligned, padded to the widest, ``gap`` pixels apart."""
    return _stack(images, 0, gap)


def grid(images: Sequence[np.ndarray], columns: int, gap: int = 6) -> np.ndarray:
    """Images in rows of ``columns`` (row-major), each row an :func:`hstack`."""
    rows = [hstack(images[i:i + columns], gap) for i in range(0, len(images), columns)]
    return vstack(rows, gap)
