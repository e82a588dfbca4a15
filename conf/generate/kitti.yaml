# KITTI 2015 with an SD2 DMS checkpoint fine-tuned on KITTI raw (conf/generator/sd2_kitti.yaml).
# Paper (Sec. 4.1 and the supplementary's sampling cost): DDPM, 32 steps, ll / rr / c; 4.12 s
# per view at 384x1280 on one A6000. Any KITTI input works: --input /data/kitti2012 --dataset
# kitti2012, or KITTI raw for the monocular Eigen split.
_base_: default.yaml
input: /data/shards/kitti2015
dataset: shards
output: /data/views/kitti2015
model: /data/models/dms-sd2-kitti
views: [ll, rr, c]
# the authors' inference conventions (dms_ray/generator/conventions.py): frames
# zero-padded at the bottom / right to their fixed size, KITTI 375x1242 (and the other KITTI sizes) -> 384x1248
conventions: auto     # the model's recorded ones, else the authors' (SD2 + --unet)
pad_to: [384, 1248]
steps: 32
scheduler: ddpm
batch_size: 2
unet_batch: 6
