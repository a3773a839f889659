# Reference Co-Me distillation for Depth Anything 3 (DA3-Giant 1.1): predictor after encoder block 9
# (the reference's inject_block_idx 8), dims 1536 -> 128 -> 1, pairwise ranking loss with K = 32768 pairs per
# segment, AdamW 1e-3 / 0.01, cosine over 2000 steps, 32 segments per optimiser step (8 per device step x 4
# accumulated), bf16-mixed on GPU (../shared/reference/come_da3_predictor_config.json).
# DA3 has one confidence map, the DualDPT head's depth_conf: the target depth names it.
# Build the cache first:
#   come-cache --model da3 --layer 9 --data /data/tartanair --out cache/da3-l9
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
  default_root_dir: runs/da3-l9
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
  cache_dir: cache/da3-l9
  layer: 9
  target: depth
  batch_size: 8
  num_workers: 4
  crop_segment: true
  permute_segment: true
