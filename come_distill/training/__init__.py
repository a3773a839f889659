"""Training: the LightningModule, the prediction writer and the `come-train` command."""
