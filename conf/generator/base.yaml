# Shared defaults of the generator fine-tuning job (dms_ray/generator/config.py).
name: dms-generator
backend: ray
data:
  crop: [64, 128]
  full_frame: false
  mirror_swap: true
  train_split: train
  val_split: val
train:
  mixed_precision: auto   # no on CPU, bf16 (or fp16 + grad scaler) on GPU
  max_grad_norm: 1.0
  seed: 0
  log_every: 10
scaling:
  workers: 1
  use_gpu: auto           # GPUs only when the Ray cluster has them
checkpoint:
  keep: 3
tracking:
  experiment: dms-generator
