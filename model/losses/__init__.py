"""The training losses: :mod:`model.losses.total` combines one loss module per head (occupancy,
detection, map, motion, planning, flow), with the focal loss, the Hungarian matching, the occupancy
class weights and the pooling of label grids to the prediction grid that they use.
"""
