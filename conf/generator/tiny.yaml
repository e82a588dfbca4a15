# The bundled tiny model (dms_ray/assets/tiny): trained on 2 CPU cores. See MODEL_CARD.md.
_base_: base.yaml
name: tiny
model:
  pretrained: "new:tiny"  # pixel-unshuffle x4 latent, UNet (64, 128, 128), x0 prediction
  tiny_seed: 0
data:
  crop: [64, 128]
train:
  max_steps: 7500
  lr_decay_start: 5500    # linear decay to lr_final at max_steps (sharper final weights)
  lr_final: 4.0e-5
  batch_size: 16
  grad_accum: 1
  effective_batch: 16
  lr: 4.0e-4
  warmup_steps: 50
  ema_decay: 0.995
  num_threads: 2
scaling:
  workers: 1
  # auto: up to 1 CPU per worker, less where data_cpus would not stay free for the reads
  cpus_per_worker: auto
  data_cpus: 1          # whole CPUs kept free on one node for Ray Data
  max_failures: 2      # a lost worker restarts the group from the last checkpoint
checkpoint:
  every_steps: 250
  keep: 3
val:
  every_steps: 500
  max_samples: 16
  steps: 20
  scheduler: ddim
  views: [r_hat, l_hat, ll, rr, c]
