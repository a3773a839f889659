"""Old import path of the scorer registry, kept so that existing code and configs still import it: the code is in `come_distill.evaluation.evaluate`."""

from come_distill.evaluation.evaluate import BASELINE_LABELS, BASELINES, Scorer, evaluate_baselines, evaluate_scorer, predictor_scorer  # noqa: F401
from come_distill.evaluation.tables import format_table  # noqa: F401
