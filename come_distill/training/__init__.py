"""Training: the DataModules (cached or online), augmentation, losses, the LightningModule and `come-train`."""
