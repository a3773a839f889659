# Reference Co-Me distillation for MapAnything v1.1: predictor after encoder block 7 (the reference's
# inject_block_idx 6), dims 1536 -> 128 -> 1, pairwise ranking loss with K = 32768 pairs per segment, AdamW
# 1e-3 / 0.01, cosine over 2000 steps, 32 segments per optimiser step (8 per device step x 4 accumulated),
# bf16-mixed on GPU (../shared/reference/come_ma_predictor_config.json).
# MapAnything has one confidence map, its dense head's conf (1 + exp of channel 4): the target depth names it.
# The reference runtime's config/model/co_me_fused_ma_3x3.yaml applies the released predictor after block 15
# (encoder_layer: 14), not after block 7 where it was trained; this project trains, exports and merges at 7.
# Build the cache first:
#   come-cache --model mapanything --layer 7 --data /data/tartanair --out cache/mapanything-l7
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
  default_root_dir: runs/mapanything-l7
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
  cache_dir: cache/mapanything-l7
  layer: 7
  target: depth
  batch_size: 8
  num_workers: 4
  crop_segment: true
  permute_segment: true
