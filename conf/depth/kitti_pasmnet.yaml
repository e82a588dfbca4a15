# KITTI (raw / 2015) stage 2 with pasmnet: the paper's crops 320x960, batch 8, cosine lr from 1e-4,
# max disparity 192; the DMS views r, ll, rr, c from jobs/generate.py (--views OUTPUT/views).
_base_: base.yaml
name: kitti_pasmnet
output: outputs/kitti_pasmnet
data:
  views: outputs/generate_kitti/views
  use: [r, ll, rr, c]
  crop: [320, 960]
  max_val: 40
model:
  backbone: pasmnet
  max_disp: 192
loss:
  kind: pasmnet          # PASMnet's published objective, the DMS minimum replacing its photometric term
train:
  batch_size: 8
  lr: 1.0e-4
  epochs: 600            # the paper's KITTI schedule (160 frames at batch 8: 20 steps an epoch)
