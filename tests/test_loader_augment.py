"""Augmentation keeps the camera geometry exact: box corners land on the same drawn pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from datatools.boxes import box_corners
from model.data.augment import (
    ImageAug,
    apply_image_aug,
    centre_image_aug,
    projection_from,
    resize_affine,
    sample_image_aug,
)

W, H = 320, 180


def _camera() -> tuple[np.ndarray, np.ndarray]:
    """A front camera 1.5 m up looking along ego +x (camera z forward, x right, y down)."""
    k = np.array([[200.0, 0.0, 160.0], [0.0, 200.0, 90.0], [0.0, 0.0, 1.0]])
    ego_from_cam = np.eye(4)
    ego_from_cam[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ego_from_cam[:3, 3] = [1.0, 0.0, 1.5]
    return k, ego_from_cam


def _project(img_from_ego: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ img_from_ego.T
    return p[:, :2] / p[:, 2:3]


def _corner_pixels() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    k, ego_from_cam = _camera()
    corners = box_corners(np.array([[12.0, 1.0, 0.8]]), np.array([[4.0, 2.0, 1.6]]), np.array([0.3]))[0]
    uv = _project(projection_from(k, ego_from_cam), corners)
    assert np.all((uv > 4) & (uv < [W - 5, H - 5])), "fixture box must be inside the image"
    return k, ego_from_cam, corners, uv


def _draw(uv: np.ndarray) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    for u, v in np.round(uv).astype(int):
        cv2.circle(img, (int(u), int(v)), 3, (255, 255, 255), -1)
    return img


@pytest.mark.parametrize("aug", [
    ImageAug((416, 234), (37, 60), (256, 160), False),   # enlarge, crop inside
    ImageAug((416, 234), (100, 74), (256, 160), True),   # enlarge, crop, flip
    ImageAug((160, 90), (-20, -35), (200, 125), True),   # shrink (padding around), flip
])
def test_box_corners_project_onto_the_drawn_corners_after_augmentation(aug):
    k, ego_from_cam, corners, uv = _corner_pixels()
    a = aug.affine((W, H))
    new_uv = _project(projection_from(a @ k, ego_from_cam), corners)
    # The updated projection equals the pixel map applied to the old pixels ...
    expected = (np.concatenate([uv, np.ones((8, 1))], axis=1) @ a.T)[:, :2]
    np.testing.assert_allclose(new_uv, expected, atol=1e-9)
    # ... and the augmented image has the drawn dots exactly there.
    out = apply_image_aug(_draw(uv), aug)
    assert out.shape == (aug.out_size[1], aug.out_size[0], 3)
    found = 0
    for u, v in new_uv:
        if 2 <= u < aug.out_size[0] - 2 and 2 <= v < aug.out_size[1] - 2:
            found += 1
            assert out[int(round(v)), int(round(u))].min() > 100, (u, v)
    assert found >= 6


def test_the_flip_mirrors_the_content_and_the_projection():
    k, ego_from_cam, corners, uv = _corner_pixels()
    aug = ImageAug((W, H), (0, 0), (W, H), True)
    new_uv = _project(projection_from(aug.affine((W, H)) @ k, ego_from_cam), corners)
    np.testing.assert_allclose(new_uv[:, 0], W - 1 - uv[:, 0], atol=1e-9)
    np.testing.assert_allclose(new_uv[:, 1], uv[:, 1], atol=1e-9)
    img = _draw(uv)
    assert np.array_equal(apply_image_aug(img, aug), img[:, ::-1])


def test_half_resolution_matches_the_pixel_centre_convention():
    a = resize_affine(0.5, 0.5)
    # The centre of the top-left 2x2 block (0.5, 0.5) becomes pixel 0 of the half-size image.
    np.testing.assert_allclose(a @ [0.5, 0.5, 1.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(a @ [W - 1, H - 1, 1.0], [W / 2 - 0.75, H / 2 - 0.75, 1.0])


def test_sampled_augmentations_stay_in_range_and_are_reproducible():
    draws = [sample_image_aug(np.random.default_rng(3), (1600, 900), (160, 96), (1.0, 1.2), 0.5) for _ in range(2)]
    assert draws[0] == draws[1]
    rng = np.random.default_rng(0)
    flips = 0
    for _ in range(200):
        aug = sample_image_aug(rng, (1600, 900), (160, 96), (1.0, 1.2), 0.5)
        assert 160 <= aug.resized[0] <= 192 and 0 <= aug.crop[0] <= aug.resized[0] - 160
        assert aug.crop[1] == aug.resized[1] - 96  # bottom kept
        flips += aug.flip
    assert 60 < flips < 140
    centre = centre_image_aug((1600, 900), (1600, 896))
    assert centre == ImageAug((1600, 900), (0, 4), (1600, 896), False)


def test_the_device_warp_matches_opencv_and_keeps_the_corners():
    import torch

    from model.data.augment import warp_images

    k, ego_from_cam, corners, uv = _corner_pixels()
    img = _draw(uv)
    img[..., 1] = np.arange(W, dtype=np.uint8)[None, :] // 2  # a gradient, so interpolation is compared too
    for aug in (ImageAug((416, 234), (100, 74), (256, 160), True), ImageAug((280, 158), (-10, -5), (256, 160), False)):
        a = aug.affine((W, H))
        ref = apply_image_aug(img, aug).astype(np.float32)
        src = torch.from_numpy(img).permute(2, 0, 1)[None].float()
        out = warp_images(src, torch.from_numpy(a)[None].float(), (160, 256))[0].permute(1, 2, 0).numpy()
        # OpenCV interpolates in 1/32-pixel fixed point: a few levels apart at sharp edges, equal elsewhere.
        assert np.abs(out - ref).mean() < 0.5 and np.abs(out - ref).max() <= 255 / 32 + 1
        new_uv = _project(projection_from(a @ k, ego_from_cam), corners)
        for u, v in new_uv:
            if 2 <= u < 254 and 2 <= v < 158:  # channel 1 holds the gradient; the dots are in 0 and 2
                assert out[int(round(v)), int(round(u)), [0, 2]].min() > 100
