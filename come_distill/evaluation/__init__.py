"""Evaluation: the merge-mask rule, its metrics, the scorers (baselines and a trained predictor), intervals, tables,
figures and pictures, and `come-masks`."""
