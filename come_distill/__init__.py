"""come-distill: distil the Co-Me confidence predictor from frozen visual geometric transformers."""

__version__ = "0.1.0"
