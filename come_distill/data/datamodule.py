"""Old import path of the cached-feature DataModule (configs name it in data.class_path), kept so that existing code and configs still import it: the code is in `come_distill.training.datamodule`."""

from come_distill.training.datamodule import CacheDataModule  # noqa: F401
