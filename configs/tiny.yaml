# A CPU run on the quick-start cache (vggt-tiny teacher, generated TartanAir-layout scenes).
# Build the cache first (see README, "Quick start"):
#   come-quickstart   (or: come-cache --model vggt-tiny --layer 4 --segment-length 8 --data quickstart/tartanair --out quickstart/cache)
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 300
  val_check_interval: 100
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  default_root_dir: quickstart/runs
model:
  latent_dim: 64
  loss: ranking
  num_pairs: 8192
  lr: 1.0e-3
data:
  cache_dir: quickstart/cache
  target: depth
  batch_size: 4
  num_workers: 0
