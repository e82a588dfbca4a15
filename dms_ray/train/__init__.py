"""What both training jobs (the generator's and stage 2's) share, plain Python / torch:

- :mod:`~dms_ray.train.checkpoints`: safe loading of a checkpoint's tensors, where a run keeps
  its checkpoints, the newest one;
- :mod:`~dms_ray.train.staging`: checkpoint folders written beside where they land, committed
  atomically or handed to Ray Train, and what a killed run left swept away;
- :mod:`~dms_ray.train.init_from`: ``train.init_from`` — weights files and the strict key check.

The Ray Train side of both jobs is in ``dms_ray.distributed``.
"""
