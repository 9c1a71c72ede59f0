"""The GaussianAD network: image backbone and FPN, the Gaussian world model and its encoder, the
temporal state, Gaussian-to-voxel splatting, the task heads (occupancy, detection, map, motion,
planning, flow, future) and the pieces they share (decoder, tokens, sparse voxels, spconv, weights).
"""
