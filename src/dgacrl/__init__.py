"""dgacrl: robot self-improvement from human-video dynamics models (DGAC), in MuJoCo, on
PyTorch Lightning + TorchRL. See README.md and docs/."""

__version__ = "0.1.0"
