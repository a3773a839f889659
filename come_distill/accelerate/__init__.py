"""Stage 2 measured: a teacher merged by a predictor (or a baseline) over a dataset, against the dense teacher.

``come-accelerate`` (:mod:`.cli`) runs :func:`.run.run` and writes the tables and figures of :mod:`.report`
and :mod:`.figures`; depth errors are :func:`.depth.depth_errors` (the paper's Table 2 rule).
"""

from come_distill.accelerate.depth import depth_errors, pixel_mask
from come_distill.accelerate.run import AccelerateConfig, RunResult, Setup, prepare, run

__all__ = ["AccelerateConfig", "RunResult", "Setup", "depth_errors", "pixel_mask", "prepare", "run"]
