"""Data: the on-disk episode format, training windows, datamodules, the experience store."""
