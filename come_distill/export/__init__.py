"""come-export: a trained predictor to the reference Co-Me format, safetensors, the Hub, TorchScript or ONNX."""

from come_distill.export.cli import export, load_predictor, main, save_safetensors

__all__ = ["export", "load_predictor", "main", "save_safetensors"]
