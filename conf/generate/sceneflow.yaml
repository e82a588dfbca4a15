# SceneFlow FlyingThings3D with an SD2 DMS checkpoint fine-tuned on it
# (conf/generator/sd2_sceneflow.yaml). Paper (Sec. 4.1 and the supplementary's sampling cost):
# DDPM, 50 steps; 5.34 s per view at 540x960 on one A6000.
_base_: default.yaml
input: /data/sceneflow
dataset: flyingthings3d
output: /data/views/sceneflow
model: /data/models/dms-sd2-sceneflow
views: [ll, rr, c]
# the authors' inference conventions (dms_ray/generator/conventions.py): frames
# zero-padded at the bottom / right to their fixed size, SceneFlow 540x960 -> 576x960
conventions: auto     # the model's recorded ones, else the authors' (SD2 + --unet)
pad_to: [576, 960]
steps: 50
scheduler: ddpm
batch_size: 2
unet_batch: 6
