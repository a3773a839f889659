"""Old import path of the online DataModule (configs name it in data.class_path), kept so that existing code and configs still import it: the code is in `come_distill.training.online`."""

from come_distill.training.online import OnlineDataModule  # noqa: F401
