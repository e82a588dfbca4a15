"""The generation job without Ray: what ``jobs/generate.py`` plans and runs, as plain Python.

- :mod:`~dms_ray.generate.plan`: ``GenerateConfig``, resume keys (``params_key``), the plan of
  what is missing, work units;
- :mod:`~dms_ray.generate.inputs`: what a job was given (shards, a bundled sample, a dataset
  folder);
- :mod:`~dms_ray.generate.rows`: raw-sample rows between the stages, generated-view rows;
- :mod:`~dms_ray.generate.stages`: the stages as plain callables (decode units, ``ViewWriter``);
- :mod:`~dms_ray.generate.outputs`: content-named view parts, duplicate removal, the errors
  table, ``Summary``.

``dms_ray.distributed.generate`` wires them into a Ray Data plan. Importing this package (or a
submodule) does not import torch or diffusers: decode tasks only need the light parts.
"""
