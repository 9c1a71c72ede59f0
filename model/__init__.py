"""The GaussianAD model, its training and its evaluation.

- :mod:`model.config`: the model configuration (read by the rules of :mod:`datatools.config_io`).
- :mod:`model.nn`: the network (backbone, Gaussian encoder, heads, temporal state, splatting).
- :mod:`model.losses`: the training losses, their target matching and label pooling.
- :mod:`model.data`: the batch contract, the streaming shard loader, augmentation, a synthetic batch.
- :mod:`model.train`: the training loop, its configuration, schedule, checkpoints and multi-GPU setup.
- :mod:`model.eval`: evaluation over a split and the metrics it reports.
"""
