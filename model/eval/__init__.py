"""Evaluation: :mod:`model.eval.evaluate` runs a checkpoint over a split and scores it with the pure
metric functions of :mod:`model.eval.metrics`, beside the input-free baselines.
"""
