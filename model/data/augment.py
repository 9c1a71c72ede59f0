"""Image augmentation that keeps the camera geometry exact: resize, crop and horizontal flip.

Every operation is an affine map of pixel coordinates, ``p' = A p`` with ``p = (u, v, 1)``, ``u``
the column and ``v`` the row, pixel centres at integers (an image of width ``W`` spans
``[-0.5, W - 0.5]``). The same ``A`` updates the intrinsics, ``K' = A K``, and therefore the
projection ``img_from_ego = K' [cam_from_ego]``, so a 3D point projects onto the same image content
before and after augmentation (the tests check this with drawn box corners).

- resize by ``(sx, sy)``: ``u' = sx (u + 0.5) - 0.5`` (OpenCV's resize uses this convention, and so
  does JPEG DCT-domain downscaling by 2);
- crop at ``(x0, y0)``: ``u' = u - x0`` (a crop window reaching outside the image pads with zeros);
- horizontal flip of an image of width ``W``: ``u' = W - 1 - u`` (the mirrored camera has a
  negative focal length in ``u``; projection stays exact).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
import torch

_AREA_BELOW = 2.0 / 3.0  # downscale factors below this are area-averaged first (bilinear would alias)

__all__ = ["ImageAug", "resize_affine", "crop_affine", "flip_affine", "sample_image_aug", "centre_image_aug", "apply_image_aug",
           "warp_images", "fit_scale", "projection_from"]


@dataclass(frozen=True)
class ImageAug:
    """One image's augmentation.

    Attributes:
        resized: ``(width, height)`` after the resize, pixels.
        crop: ``(x0, y0)`` top-left corner of the output window in the resized image, pixels.
        out_size: ``(width, height)`` of the output, pixels.
        flip: mirror the output horizontally.
    """

    resized: tuple[int, int]
    crop: tuple[int, int]
    out_size: tuple[int, int]
    flip: bool

    def affine(self, in_size: tuple[int, int]) -> np.ndarray:
        """``(3, 3)`` float64 pixel map from an ``in_size = (width, height)`` image to the output."""
        a = resize_affine(self.resized[0] / in_size[0], self.resized[1] / in_size[1])
        a = crop_affine(*self.crop) @ a
        if self.flip:
            a = flip_affine(self.out_size[0]) @ a
        return a


def resize_affine(sx: float, sy: float) -> np.ndarray:
    """Pixel map of a resize by factors ``sx`` (columns) and ``sy`` (rows)."""
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def crop_affine(x0: float, y0: float) -> np.ndarray:
    """Pixel map of a crop whose top-left corner is ``(x0, y0)``."""
    return np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])


def flip_affine(width: int) -> np.ndarray:
    """Pixel map of a horizontal flip of an image ``width`` pixels wide."""
    return np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def fit_scale(in_size: tuple[int, int], out_size: tuple[int, int]) -> float:
    """The resize factor that makes the image as wide as the output (nuScenes 1600 -> model width)."""
    return out_size[0] / in_size[0]


def sample_image_aug(rng: np.random.Generator, in_size: tuple[int, int], out_size: tuple[int, int],
                     scale_range: tuple[float, float], flip_prob: float) -> ImageAug:
    """Draw one augmentation.

    The image is resized by ``fit_scale x U(scale_range)``; the crop keeps the bottom of the image
    (where the road is; the sky at the top carries little) and takes a random horizontal offset;
    the flip happens with probability ``flip_prob``.

    Args:
        rng: the generator (seeded per sample by the loader, so runs are reproducible).
        in_size, out_size: ``(width, height)`` pixels.
        scale_range: ``(low, high)`` factor range relative to :func:`fit_scale`.
        flip_prob: probability of a horizontal flip.
    """
    s = fit_scale(in_size, out_size) * float(rng.uniform(*scale_range))
    rw, rh = max(int(round(in_size[0] * s)), 1), max(int(round(in_size[1] * s)), 1)
    x0 = int(rng.integers(0, rw - out_size[0] + 1)) if rw > out_size[0] else (rw - out_size[0]) // 2
    y0 = rh - out_size[1]
    return ImageAug((rw, rh), (x0, y0), out_size, bool(rng.random() < flip_prob))


def centre_image_aug(in_size: tuple[int, int], out_size: tuple[int, int]) -> ImageAug:
    """The deterministic evaluation transform: fit the width, keep the bottom, no flip."""
    s = fit_scale(in_size, out_size)
    rw, rh = max(int(round(in_size[0] * s)), 1), max(int(round(in_size[1] * s)), 1)
    return ImageAug((rw, rh), ((rw - out_size[0]) // 2, rh - out_size[1]), out_size, False)


def apply_image_aug(image: np.ndarray, aug: ImageAug, out: Optional[np.ndarray] = None) -> np.ndarray:
    """Apply ``aug`` to an ``(H, W, 3)`` uint8 image.

    One ``cv2.warpAffine`` with the pixel map (bilinear, zero outside the image) does the resize,
    crop and flip in a single pass; a strong downscale (below 2/3) first shrinks with area averaging
    so that it does not alias.

    Args:
        image: ``(H, W, 3)`` uint8.
        aug: the augmentation.
        out: optional ``(out_h, out_w, 3)`` uint8 C-contiguous destination (written in place).
    Returns:
        ``(out_h, out_w, 3)`` uint8 (``out`` when given).
    """
    h, w = image.shape[:2]
    ow, oh = aug.out_size
    if out is None:
        out = np.empty((oh, ow, image.shape[2]), dtype=image.dtype)
    src, in_size = image, (w, h)
    if aug.resized[0] < _AREA_BELOW * w:
        src = cv2.resize(image, aug.resized, interpolation=cv2.INTER_AREA)
        in_size = aug.resized
        a = ImageAug(aug.resized, aug.crop, aug.out_size, aug.flip).affine(in_size)
    else:
        a = aug.affine(in_size)
    cv2.warpAffine(src, a[:2], (ow, oh), dst=out, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                   borderValue=0)
    return out


def warp_images(images: torch.Tensor, affines: torch.Tensor, out_size: tuple[int, int]) -> torch.Tensor:
    """Apply per-image pixel maps on the device: the same result as :func:`apply_image_aug`'s warp.

    Bilinear sampling with zeros outside the source, in the pixel-centre convention of this module
    (``grid_sample`` with ``align_corners=False``), so it runs wherever the batch lives (a GPU does
    the resize / crop / flip of a whole batch in well under a millisecond).

    Args:
        images: ``(N, K, H, W)`` float source images (any channel count ``K``).
        affines: ``(N, 3, 3)`` maps from source pixels to output pixels (:meth:`ImageAug.affine`).
        out_size: ``(out_h, out_w)``.
    Returns:
        ``(N, K, out_h, out_w)``, same dtype and device as ``images``.
    """
    n, _, h, w = images.shape
    oh, ow = out_size
    inv = torch.linalg.inv(affines.to(torch.float64))
    v, u = torch.meshgrid(torch.arange(oh, dtype=torch.float64, device=images.device),
                          torch.arange(ow, dtype=torch.float64, device=images.device), indexing="ij")
    dst = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, -1, 3)
    src = dst @ inv.transpose(1, 2)  # (N, oh*ow, 3) source pixel coordinates
    gx = (2.0 * src[..., 0] + 1.0) / w - 1.0
    gy = (2.0 * src[..., 1] + 1.0) / h - 1.0
    grid = torch.stack([gx, gy], dim=-1).reshape(n, oh, ow, 2).to(images.dtype)
    return torch.nn.functional.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def projection_from(intrinsics: np.ndarray, ego_from_cam: np.ndarray) -> np.ndarray:
    """``img_from_ego`` ``(4, 4)``: ``K`` padded to 4x4 times ``cam_from_ego`` (rigid inverse).

    Args:
        intrinsics: ``(3, 3)`` pixel-from-camera matrix.
        ego_from_cam: ``(4, 4)`` camera pose in the ego frame.
    Returns:
        ``(4, 4)`` float64; ``img_from_ego @ [x, y, z, 1]`` = ``(u·d, v·d, d, 1)`` with ``d`` the depth.
    """
    k4 = np.eye(4)
    k4[:3, :3] = intrinsics
    r = ego_from_cam[:3, :3]
    cam_from_ego = np.eye(4)
    cam_from_ego[:3, :3] = r.T
    cam_from_ego[:3, 3] = -r.T @ ego_from_cam[:3, 3]
    return k4 @ cam_from_ego
