"""The bird's-eye-view canvas: an exact affine map between metres in the ego frame and pixels.

Orientation (the one every BEV picture of the project uses)::

          x (forward) up
              ^
              |
    y (left) <--o          image column u grows to the right (towards -y),
                           image row    v grows downwards   (towards -x)

    u = margin_left + (y_max - y) * pixels_per_metre
    v = margin_top  + (x_max - x) * pixels_per_metre

Axes carry ticks labelled in metres and a scale bar, so a picture never invites reading voxel indices
as metres. Pixel ``(u, v)`` (integers) covers ``[u, u + 1) x [v, v + 1)``; a raster cell is coloured by
the metric point at its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from datatools.grid import GridSpec
from datatools.viz.legend import put_text
from datatools.viz.palette import BACKGROUND, EMPTY_COLOR, FOREGROUND

__all__ = ["BevView"]


@dataclass(frozen=True)
class BevView:
    """A BEV plot area of ``x_range`` x ``y_range`` metres at ``pixels_per_metre``, inside margins.

    Attributes:
        x_range: ``(x_min, x_max)`` metres, forward axis (bottom .. top of the plot).
        y_range: ``(y_min, y_max)`` metres, left axis (right .. left of the plot).
        pixels_per_metre: scale; choose it so that ``voxel_size * pixels_per_metre`` is a whole
            number and every voxel is the same number of pixels.
        margin: ``(left, top, right, bottom)`` pixels around the plot area, for ticks and labels.
    """

    x_range: tuple[float, float] = (-50.0, 50.0)
    y_range: tuple[float, float] = (-50.0, 50.0)
    pixels_per_metre: float = 8.0
    margin: tuple[int, int, int, int] = (48, 30, 12, 44)

    def __post_init__(self) -> None:
        if self.x_range[1] <= self.x_range[0] or self.y_range[1] <= self.y_range[0]:
            raise ValueError(f"BevView ranges must be increasing: x {self.x_range}, y {self.y_range}")
        if self.pixels_per_metre <= 0:
            raise ValueError(f"BevView.pixels_per_metre must be positive, got {self.pixels_per_metre}")

    @classmethod
    def for_grid(cls, grid: GridSpec, pixels_per_voxel: int = 4, margin: tuple[int, int, int, int] | None = None
                 ) -> BevView:
        """The view covering ``grid``'s xy range with ``pixels_per_voxel`` pixels per voxel edge."""
        kwargs = {} if margin is None else {"margin": margin}
        return cls((grid.range_min[0], grid.range_max[0]), (grid.range_min[1], grid.range_max[1]),
                   pixels_per_voxel / grid.voxel_size[0], **kwargs)

    # ----------------------------------------------------------------------------------- sizes
    @property
    def plot_size(self) -> tuple[int, int]:
        """``(width, height)`` of the plot area in pixels."""
        return (int(round((self.y_range[1] - self.y_range[0]) * self.pixels_per_metre)),
                int(round((self.x_range[1] - self.x_range[0]) * self.pixels_per_metre)))

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` of the whole picture, margins included."""
        w, h = self.plot_size
        left, top, right, bottom = self.margin
        return w + left + right, h + top + bottom

    @property
    def plot_origin(self) -> tuple[int, int]:
        """``(u, v)`` of the plot area's top-left pixel."""
        return self.margin[0], self.margin[1]

    # ------------------------------------------------------------------------------- mappings
    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Metres to pixels.

        Args:
            xy: ``(N, 2+)`` ego-frame ``x, y`` metres (extra columns ignored).
        Returns:
            ``(N, 2)`` float64 ``(u, v)``; ``floor`` gives the pixel that contains the point.
        """
        p = np.asarray(xy, np.float64).reshape(-1, np.shape(xy)[-1])
        u = self.margin[0] + (self.y_range[1] - p[:, 1]) * self.pixels_per_metre
        v = self.margin[1] + (self.x_range[1] - p[:, 0]) * self.pixels_per_metre
        return np.stack([u, v], axis=1)

    def to_metres(self, uv: np.ndarray) -> np.ndarray:
        """Pixels ``(N, 2)`` ``(u, v)`` (floats; a pixel's centre is ``+0.5``) -> ``(N, 2)`` ``(x, y)`` metres."""
        p = np.asarray(uv, np.float64).reshape(-1, 2)
        y = self.y_range[1] - (p[:, 0] - self.margin[0]) / self.pixels_per_metre
        x = self.x_range[1] - (p[:, 1] - self.margin[1]) / self.pixels_per_metre
        return np.stack([x, y], axis=1)

    def pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Metric coordinates of the plot area's pixel centres, separable by axis.

        Returns:
            ``x`` of every plot row ``(H,)`` and ``y`` of every plot column ``(W,)``, metres.
        """
        w, h = self.plot_size
        x = self.x_range[1] - (np.arange(h) + 0.5) / self.pixels_per_metre
        y = self.y_range[1] - (np.arange(w) + 0.5) / self.pixels_per_metre
        return x, y

    def metres_to_pixels(self, metres: float) -> int:
        return int(round(metres * self.pixels_per_metre))

    # -------------------------------------------------------------------------------- drawing
    def canvas(self) -> np.ndarray:
        """A blank picture: the plot area in the empty-space colour, margins in the background colour."""
        w, h = self.image_size
        img = np.empty((h, w, 3), np.uint8)
        img[:] = BACKGROUND
        u0, v0 = self.plot_origin
        pw, ph = self.plot_size
        img[v0:v0 + ph, u0:u0 + pw] = EMPTY_COLOR
        return img

    def paste_plot(self, img: np.ndarray, plot: np.ndarray) -> None:
        """Copy an ``(H, W, 3)`` plot-area raster (from :meth:`pixel_centres`) into the picture, in place."""
        u0, v0 = self.plot_origin
        pw, ph = self.plot_size
        if plot.shape[:2] != (ph, pw):
            raise ValueError(f"plot raster is {plot.shape[:2]}, the view's plot area is {(ph, pw)}")
        img[v0:v0 + ph, u0:u0 + pw] = plot

    def clear_margins(self, img: np.ndarray) -> None:
        """Repaint everything outside the plot area with the background (layers that ran past the
        plot's edge), in place; call it before :meth:`draw_axes`."""
        u0, v0 = self.plot_origin
        pw, ph = self.plot_size
        img[:v0] = BACKGROUND
        img[v0 + ph:] = BACKGROUND
        img[:, :u0] = BACKGROUND
        img[:, u0 + pw:] = BACKGROUND

    def draw_axes(self, img: np.ndarray, tick: float = 10.0, scale_bar: float = 10.0) -> None:
        """Frame, ticks every ``tick`` metres labelled in metres, axis names, and a scale bar, in place."""
        u0, v0 = self.plot_origin
        pw, ph = self.plot_size
        cv2.rectangle(img, (u0 - 1, v0 - 1), (u0 + pw, v0 + ph), FOREGROUND, 1)
        for x in _ticks(self.x_range, tick):
            v = int(round(self.to_pixel(np.array([[x, 0.0]]))[0, 1]))
            cv2.line(img, (u0 - 5, v), (u0 - 1, v), FOREGROUND, 1)
            put_text(img, f"{x:g}", (u0 - 8, v + 4), scale=0.38, anchor="right")
        for y in _ticks(self.y_range, tick):
            u = int(round(self.to_pixel(np.array([[0.0, y]]))[0, 0]))
            cv2.line(img, (u, v0 + ph), (u, v0 + ph + 4), FOREGROUND, 1)
            put_text(img, f"{y:g}", (u, v0 + ph + 17), scale=0.38, anchor="center")
        if self.margin[1] >= 24 and self.margin[3] >= 40:
            put_text(img, "x forward [m]  ^", (4, v0 - 10), scale=0.42)
            put_text(img, "<  y left [m]", (u0 + pw // 2, v0 + ph + 36), scale=0.42, anchor="center")
        else:  # compact panels: one short reminder under the ticks
            put_text(img, "[m]", (u0 - 8, v0 + ph + 17), scale=0.38, anchor="right")
        # The scale bar sits inside the plot, bottom right, on a dark plate so it reads on any colour.
        bar = self.metres_to_pixels(scale_bar)
        if bar < pw // 2:
            ub, vb = u0 + pw - 12 - bar, v0 + ph - 14
            cv2.rectangle(img, (ub - 6, vb - 20), (ub + bar + 6, vb + 7), BACKGROUND, -1)
            cv2.rectangle(img, (ub, vb - 2), (ub + bar, vb + 2), FOREGROUND, -1)
            put_text(img, f"{scale_bar:g} m", (ub + bar // 2, vb - 7), scale=0.4, anchor="center")


def _ticks(rng: tuple[float, float], step: float) -> np.ndarray:
    first = np.ceil(rng[0] / step) * step
    return np.arange(first, rng[1] + 1e-9, step)
