"""Evaluation: the merge-mask rule, its metrics, the training-free baselines, intervals and `come-masks`."""
