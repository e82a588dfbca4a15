# DMS paper settings for kitti (ICCV 2025, Sec. 4.1): SD2 fine-tuned at 384x1248 (padded frames),
# Adam, constant lr 2e-5, effective batch 16 through gradient accumulation, fp16, frozen VAE and
# text encoder, DDPM 1000 steps; the prediction type (v for SD2 768) is read from the scheduler.
# Sampling: 32 DDPM steps. Set model.pretrained to your local Stable Diffusion 2 folder.
# Training data: KITTI raw, without the KITTI 2012 / 2015 training frames stage 2 evaluates on
# (jobs/make_shards.py). train.init_from=RUN starts the UNet from another DMS generator
# (weights only, step 0); model.pretrained stays the SD2 folder.
_base_: base.yaml
name: sd2-kitti
model:
  pretrained: /path/to/stable-diffusion-2
  widen_mode: copy_half
  conventions: auto       # an SD2 folder: the authors' (unpadded prompt tokens), recorded in dms.json
  gradient_checkpointing: true
data:
  crop: [384, 1248]
  full_frame: true        # whole frames padded to 384x1248 (make shards at that size)
  train_split: all        # the kitti_raw layout's split; validate on the KITTI 2015 val rows
  val_split: val          # (--split kitti2015/train160_val40): --data RAW_SHARDS,KITTI15_SHARDS
train:
  max_steps: 27000     # the paper's epochs on KITTI raw at batch 16: about 27 k steps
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
  steps: 32
  scheduler: ddpm
  views: [r_hat, l_hat]
