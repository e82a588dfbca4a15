# Stage 2 defaults: the DMS paper's settings where it gives them (Sec. 4, supplementary):
# batch 8, Adam with a cosine schedule from 1e-4, max disparity 192.
name: depth
output: outputs/depth
data:
  path: ""
  views: oracle          # or a generated-view folder (jobs/generate.py OUTPUT/views)
  use: [r]               # the paper's DMS row: [r, ll, rr, c]
  train_split: train
  val_split: val
  crop: [256, 512]
  max_val: 16
  shuffle_buffer: 64
model:
  backbone: pasmnet      # the paper's ablation baseline
  tiny: false
  kwargs: {}
  max_disp: 192
train:
  batch_size: 8          # per worker
  lr: 1.0e-4
  min_lr_ratio: 0.0
  max_steps: 0
  epochs: 20
  grad_clip: 1.0
  amp: auto              # fp16 + GradScaler on CUDA, fp32 on CPU
  seed: 0
  eval_every: 1000
  checkpoint_every: 1000
  keep_last: 2
  log_every: 50
loss:
  alpha: 0.85
  smoothness: 1.0e-3
  automask: false
  scales: 4
  sequence_gamma: 0.9
  clamp_disp: true   # straight-through clamp of the outputs to [0, model.max_disp] before the loss (training only)
augment:
  prob: 0.5
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  hue: 0.1
  target: network
eval:
  pictures: 2
  depth: false
scaling:
  workers: 1
  use_gpu: auto
  # auto: up to 1 CPU per worker, less where data_cpus would not stay free for Ray Data
  cpus_per_worker: auto
  data_cpus: 1          # whole CPUs kept free on one node for Ray Data
  max_failures: 2      # a lost worker restarts the group from the last checkpoint
tracking:
  enabled: true
  experiment: dms-depth
