"""Old import path of the merge-mask rule, kept so that existing code and configs still import it: the code is in `come_distill.evaluation.masks`."""

from come_distill.evaluation.masks import (  # noqa: F401
    MERGE_RATIOS,
    activate,
    expand_mask_to_patches,
    group_scores,
    iou,
    merge_mask,
)
