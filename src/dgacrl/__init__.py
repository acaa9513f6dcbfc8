"""dgacrl: robot self-improvement from human-video dynamics models (DGAC), in MuJoCo, on
PyTorch Lightning + TorchRL. See README.md and docs/."""

import os as _os
import sys as _sys

# Headless Linux: render offscreen through EGL (Mesa llvmpipe on CPU machines) unless the user chose.
if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
