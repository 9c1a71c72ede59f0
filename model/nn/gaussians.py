"""The typed set of 3D semantic Gaussians and its covariance convention.

Covariance convention (the one used everywhere in the project):

    Σ = R · S · Sᵀ · Rᵀ,   S = diag(scale_x, scale_y, scale_z),   R = R(rotation)

``scales`` are standard deviations in metres along the Gaussian's local axes, ``rotations`` are unit
quaternions (w, x, y, z) rotating local axes into the ego frame (column ``a`` of ``R`` is local axis
``a`` expressed in ego coordinates). The precision is ``Σ⁻¹ = R · S⁻² · Rᵀ``; a point ``p`` has
density ``exp(-½ (p - μ)ᵀ Σ⁻¹ (p - μ))`` (no normalising constant: opacity sets the amplitude).

Semantics are logits over the 16 semantic occupancy classes (ids 1..16, in that order); the empty
class is not a Gaussian property, it comes from the density (see :mod:`model.nn.occupancy`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from datatools.classes import SEMANTIC_CLASSES
from datatools.grid import GridSpec
from model.nn.quaternion import (
    full_precision,
    matrix_to_quaternion,
    normalize_quaternion,
    quaternion_multiply,
    quaternion_to_matrix,
)

__all__ = ["GaussianSet", "cat_gaussians", "NUM_SEMANTIC_CLASSES", "uniform_unit_means", "PriorAnchors", "anchors_from_prior"]

NUM_SEMANTIC_CLASSES = len(SEMANTIC_CLASSES)
"""Gaussian semantic channels: occupancy ids 1..16 (channel ``c`` is id ``c + 1``)."""


@dataclass(frozen=True)
class GaussianSet:
    """A batch of Gaussian sets, all in one frame (the current ego frame unless stated otherwise).

    Attributes:
        means: ``(B, N, 3)`` float, metres.
        scales: ``(B, N, 3)`` float, standard deviations (m) along the local axes, > 0.
        rotations: ``(B, N, 4)`` float, unit quaternions (w, x, y, z), local -> frame.
        opacities: ``(B, N)`` float in (0, 1).
        semantics: ``(B, N, 16)`` float logits over occupancy ids 1..16.
        features: ``(B, N, D)`` float, the Gaussian's query feature.
    """

    means: Tensor
    scales: Tensor
    rotations: Tensor
    opacities: Tensor
    semantics: Tensor
    features: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.means.shape[0])

    @property
    def num(self) -> int:
        return int(self.means.shape[1])

    def rotation_matrices(self) -> Tensor:
        """``(B, N, 3, 3)`` float32 (or wider): local -> frame rotations."""
        with full_precision(self.rotations):
            return quaternion_to_matrix(normalize_quaternion(_at_least_fp32(self.rotations)))

    def covariances(self) -> Tensor:
        """``(B, N, 3, 3)`` Σ = R S Sᵀ Rᵀ, m², float32 even under autocast."""
        with full_precision(self.scales):
            r = self.rotation_matrices()
            return (r * _at_least_fp32(self.scales).pow(2)[..., None, :]) @ r.transpose(-1, -2)

    def precisions(self) -> Tensor:
        """``(B, N, 3, 3)`` Σ⁻¹ = R S⁻² Rᵀ, m⁻², float32 even under autocast."""
        with full_precision(self.scales):
            r = self.rotation_matrices()
            return (r * _at_least_fp32(self.scales).pow(-2)[..., None, :]) @ r.transpose(-1, -2)

    def semantic_probs(self) -> Tensor:
        """``(B, N, 16)`` softmax of the semantic logits."""
        return torch.softmax(self.semantics, dim=-1)

    def transformed(self, target_from_source: Tensor) -> GaussianSet:
        """The same Gaussians in another frame.

        Args:
            target_from_source: ``(B, 4, 4)`` rigid transforms (differentiable: gradients reach them).
        Returns:
            Means and rotations moved; scales, opacities, semantics, features unchanged.
        """
        with full_precision(self.means):
            dtype = torch.promote_types(self.means.dtype, torch.float32)
            t = target_from_source.to(dtype)
            r = t[:, :3, :3]
            means = self.means.to(dtype) @ r.transpose(-1, -2) + t[:, None, :3, 3]
            q_t = _matrix_to_quaternion_batch(r)
            own = self.rotations.to(dtype)
            rotations = quaternion_multiply(q_t[:, None, :].expand_as(own), own)
        return replace(self, means=means, rotations=rotations)

    def select(self, index: Tensor) -> GaussianSet:
        """Gaussians ``index`` ``(B, K)`` int64 of each sample -> a set of K per sample."""
        def take(x: Tensor) -> Tensor:
            if x.dim() == 2:
                return x.gather(1, index)
            return x.gather(1, index[..., None].expand(-1, -1, x.shape[-1]))

        return GaussianSet(take(self.means), take(self.scales), take(self.rotations), take(self.opacities),
                           take(self.semantics), take(self.features))

    def detach(self) -> GaussianSet:
        return GaussianSet(self.means.detach(), self.scales.detach(), self.rotations.detach(),
                           self.opacities.detach(), self.semantics.detach(), self.features.detach())


def cat_gaussians(sets: list[GaussianSet]) -> GaussianSet:
    """The Gaussians of several sets of one batch, side by side: ``(B, N_1 + N_2 + ..., ...)``."""
    names = ("means", "scales", "rotations", "opacities", "semantics", "features")
    return GaussianSet(*(torch.cat([getattr(g, n) for g in sets], dim=1) for n in names))


def _at_least_fp32(x: Tensor) -> Tensor:
    return x.to(torch.promote_types(x.dtype, torch.float32))


def _matrix_to_quaternion_batch(r: Tensor) -> Tensor:
    """Differentiable rotation ``(B, 3, 3)`` -> quaternion ``(B, 4)`` for the rigid transforms we
    meet (ego motions: mostly yaw). Uses the trace branch where it is well conditioned and falls back
    to the general method otherwise."""
    trace = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    ok = trace > -0.9
    if bool(ok.all()):
        w = 0.5 * torch.sqrt((1 + trace).clamp_min(1e-12))
        return torch.stack([w, (r[:, 2, 1] - r[:, 1, 2]) / (4 * w), (r[:, 0, 2] - r[:, 2, 0]) / (4 * w),
                            (r[:, 1, 0] - r[:, 0, 1]) / (4 * w)], dim=-1)
    return matrix_to_quaternion(r)


def uniform_unit_means(num: int, generator: torch.Generator | None = None) -> Tensor:
    """``(num, 3)`` uniform samples in (0.01, 0.99)³: the initial means in grid-unit coordinates.

    Kept off the faces so the logit parameterisation of the means stays finite.
    """
    return 0.01 + 0.98 * torch.rand(num, 3, generator=generator)


@dataclass(frozen=True)
class PriorAnchors:
    """Initial Gaussians that draw a per-voxel label prior (see :func:`anchors_from_prior`).

    Attributes:
        means: ``(K, 3)`` float64 metres, the grid's frame.
        scales: ``(K, 3)`` float64 standard deviations (m) along x, y, z (axis-aligned).
        classes: ``(K,)`` int64 occupancy ids in 1..16.
    """

    means: np.ndarray
    scales: np.ndarray
    classes: np.ndarray


def anchors_from_prior(labels: np.ndarray, grid: GridSpec, num: int, scale_min: float, scale_max: float,
                       spread: float = 1.5) -> PriorAnchors:
    """At most ``num`` axis-aligned Gaussians that cover the occupied voxels of a label prior.

    The occupied voxels (ids 1..16) are binned into cubic cells, the cell edge the smallest (on a
    1.1x ladder from the voxel size) that gives at most ``num`` non-empty cells; each cell becomes
    one Gaussian at the centroid of its voxels, of their most frequent class, whose standard
    deviation per axis is ``spread`` times that of its voxels (a voxel counting as a uniform cube),
    clamped to ``[scale_min, scale_max]``: neighbouring Gaussians then overlap enough for the
    density rule of :mod:`model.nn.occupancy` to call the space between them occupied.

    Args:
        labels: ``(X, Y, Z)`` int ids on ``grid`` (0 and 17 are not drawn).
        grid: the grid of ``labels``.
        num: Gaussians available (>= 1).
        scale_min, scale_max: the model's bounds on a standard deviation, metres.
        spread: factor on the voxels' standard deviation.
    Returns:
        :class:`PriorAnchors` with ``K <= num`` (``K = 0`` when nothing is occupied).
    """
    labels = np.asarray(labels)
    if labels.shape != tuple(grid.shape):
        raise ValueError(f"prior of shape {labels.shape} is not on the grid {tuple(grid.shape)}")
    occupied = (labels >= 1) & (labels <= NUM_SEMANTIC_CLASSES)
    idx = np.argwhere(occupied)
    if len(idx) == 0 or num < 1:
        return PriorAnchors(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64))
    voxel = np.asarray(grid.voxel_size, np.float64)
    lo = np.asarray(grid.range_min, np.float64)
    centres = lo + (idx + 0.5) * voxel
    cls = labels[tuple(idx.T)].astype(np.int64)
    edge = float(voxel.min())
    while True:
        cell = np.floor((centres - lo) / edge).astype(np.int64)
        keys, inverse = np.unique(cell, axis=0, return_inverse=True)
        if len(keys) <= num:
            break
        edge *= 1.1
    inverse = inverse.reshape(-1)
    k = len(keys)
    count = np.bincount(inverse, minlength=k).astype(np.float64)
    means = np.stack([np.bincount(inverse, centres[:, a], k) for a in range(3)], 1) / count[:, None]
    second = np.stack([np.bincount(inverse, centres[:, a] ** 2, k) for a in range(3)], 1) / count[:, None]
    var = np.maximum(second - means ** 2, 0.0) + voxel ** 2 / 12.0
    scales = np.clip(spread * np.sqrt(var), scale_min, scale_max)
    votes = np.zeros((k, NUM_SEMANTIC_CLASSES + 1), np.int64)
    np.add.at(votes, (inverse, cls), 1)
    return PriorAnchors(means, scales, votes.argmax(axis=1).astype(np.int64))
