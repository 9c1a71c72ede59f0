"""Training: the loop (:mod:`model.train.loop`), the trainer configuration and its presets, the
learning-rate schedule, checkpoints and the distributed (DDP) setup.
"""
