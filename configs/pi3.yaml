# Reference Co-Me distillation for Pi3: predictor after encoder block 15, dims 1024 -> 128 -> 1,
# pairwise ranking loss with K = 32768 pairs per segment, AdamW 1e-3 / 0.01, cosine over 2000 steps,
# 32 segments per optimiser step (8 per device step x 4 accumulated), bf16-mixed on GPU.
# Pi3 has one confidence map (the raw logit of its confidence head): depth, point and min all name it.
# Build the cache first:
#   come-cache --model pi3 --layer 15 --data /data/tartanair --out cache/pi3-l15
seed_everything: 0
trainer:
  accelerator: auto
  devices: auto
  precision: bf16-mixed
  max_steps: 2000
  accumulate_grad_batches: 4
  val_check_interval: 200   # a multiple of accumulate_grad_batches, so checkpoints fall on optimiser steps
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  default_root_dir: runs/pi3-l15
model:
  latent_dim: 128
  mlp_ratio: 2.0
  num_heads: 1
  kernel_size: 3
  num_registers: 0
  loss: ranking
  num_pairs: 32768
  lr: 1.0e-3
  min_lr: 1.0e-6
  weight_decay: 0.01
  group: [3, 3]
data:
  cache_dir: cache/pi3-l15
  layer: 15
  target: depth
  batch_size: 8
  num_workers: 4
  crop_segment: true
  permute_segment: true
