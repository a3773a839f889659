"""Old import path of the 95% interval, kept so that existing code and configs still import it: the code is in `come_distill.evaluation.statistics`."""

from come_distill.evaluation.statistics import T_975, UNIT_RANGE, Z_95, t_975, t_interval  # noqa: F401
