"""What the model reads: the :class:`~model.data.batch.Batch` contract, its packed in-transit form,
the streaming webdataset loader, image augmentation, and a self-consistent synthetic batch for tests
and benchmarks (:mod:`model.data.synthetic`).
"""
