"""Training: the loop (:mod:`model.train.loop`), the trainer configuration and its presets, a run's
configuration from a preset or a file (:mod:`model.train.run_config`), the learning-rate schedule,
checkpoints and the distributed (DDP) setup.
"""
