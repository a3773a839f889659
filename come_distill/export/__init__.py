"""Export: `come-export` (cli.py) and the deployable TorchScript / ONNX files (deploy.py).

`load_predictor` and `save_safetensors` live in `come_distill.predictor.io`; they are named here too because
this was their documented path before.
"""

from come_distill.export.cli import export, main
from come_distill.predictor.io import load_predictor, save_safetensors

__all__ = ["export", "load_predictor", "main", "save_safetensors"]
