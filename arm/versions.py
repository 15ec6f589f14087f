"""What the venv runs (arm/check.sh's venv step, inside the root): versions, numpy's CPU
features and BLAS, the kernels. The last line is the step's summary."""

import importlib.metadata as metadata
import platform

import numpy

try:
    from numpy._core._multiarray_umath import __cpu_features__ as features  # numpy 2
except ImportError:
    from numpy.core._multiarray_umath import __cpu_features__ as features  # numpy 1

import mpc._native as kernels

versions = " ".join(
    f"{name} {metadata.version(name)}"
    for name in ("numpy", "scipy", "daqp", "pymavlink", "pyulog", "fastcrc")
)
print("numpy CPU features:", " ".join(k for k, v in features.items() if v))
numpy.show_config()
print(f"python {platform.python_version()} {platform.machine()}: {versions}")
print("kernels:", kernels.description)
