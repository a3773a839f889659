"""`come-sweep`: ablation grids of `come-train` runs, training-free baselines, result tables and figures."""
