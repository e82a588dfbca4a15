"""The Ray wiring: the only package besides dms_ray.sweep that imports Ray."""
