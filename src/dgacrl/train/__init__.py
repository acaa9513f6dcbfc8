"""Training: the Lightning module, the shared trainer, pretraining, model bundles."""
