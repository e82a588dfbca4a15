# DMS paper settings for sceneflow (ICCV 2025, Sec. 4.1): SD2 fine-tuned at 576x960 (padded frames),
# Adam, constant lr 2e-5, effective batch 16 through gradient accumulation, fp16, frozen VAE and
# text encoder, DDPM 1000 steps; the prediction type (v for SD2 768) is read from the scheduler.
# Sampling: 50 DDPM steps. Set model.pretrained to your local Stable Diffusion 2 folder.
# Training data: FlyingThings3D (SceneFlow), pairs with > 80 % occluded pixels dropped
# (jobs/make_shards.py). train.init_from=RUN starts the UNet from another DMS generator
# (weights only, step 0); model.pretrained stays the SD2 folder.
_base_: base.yaml
name: sd2-sceneflow
model:
  pretrained: /path/to/stable-diffusion-2
  widen_mode: copy_half
  conventions: auto       # an SD2 folder: the authors' (unpadded prompt tokens), recorded in dms.json
  gradient_checkpointing: true
data:
  crop: [576, 960]
  full_frame: true        # whole frames padded to 576x960 (make shards at that size)
  train_split: TRAIN      # the flyingthings3d layout's splits: --data TRAIN_SHARDS,TEST_SHARDS
  val_split: TEST
train:
  max_steps: 25000     # the paper's epochs on FlyingThings3D at batch 16: about 25 k steps
  batch_size: 2
  grad_accum: 8           # 1 worker: 1 x 2 x 8 = 16; with 8 GPUs use grad_accum=1
  effective_batch: 16
  lr: 2.0e-5
  warmup_steps: 0
  mixed_precision: fp16
  ema_decay: 0.0
scaling:
  workers: 1
  use_gpu: auto
  cpus_per_worker: 4
checkpoint:
  every_steps: 1000
  keep: 3
  save_frozen: "no"       # checkpoints hold unet/ + dms.json naming the base SD2 folder
val:
  every_steps: 1000
  max_samples: 8
  steps: 50
  scheduler: ddpm
  views: [r_hat, l_hat]
