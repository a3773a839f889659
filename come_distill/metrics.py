"""Old import path of the merge-mask metrics, kept so that existing code and configs still import it: the code is in `come_distill.evaluation.metrics`."""

from come_distill.evaluation.metrics import Z_95, MergeMaskIoU, SegmentSpearman  # noqa: F401
