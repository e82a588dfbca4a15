"""Classical baselines beside the generator and the networks (plain torch / numpy, no Ray).

- :mod:`~dms_ray.baselines.sgm`: semi-global matching (aggregation, selection, checks, hole
  filling); :mod:`~dms_ray.baselines.sgm_cost` its matching costs;
  :mod:`~dms_ray.baselines.sgm_kernels` their compiled (numba) CPU kernels;
- :mod:`~dms_ray.baselines.warp`: the copy and SGM forward-warp baselines for generated views,
  and OpenCV's StereoSGBM for reference.

Stage-2 training (``dms_ray.depth``) never imports them.
"""
