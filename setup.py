"""The optional compiled extensions (mpc._kernels, daemon._framing); the rest is in pyproject.toml.

``optional=True``: where no C compiler is present the build goes on without the extension and
``mpc`` uses its pure-Python kernels (docs/performance.md, "Compiled kernels").
"""

import sys

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "mpc._kernels",
            ["mpc/_kernels.c"],
            # No fused multiply-adds behind our back: the same results on every architecture.
            extra_compile_args=["-O3", "-ffp-contract=off", "-std=c99"],
            # dlopen/dlsym (DAQP's C entry, mpc/_kernels.c): in libdl before glibc 2.34.
            libraries=["dl"] if sys.platform.startswith("linux") else [],
            optional=True,
        ),
        # The daemon's framing of raw MAVLink frames (daemon/_framing.c); the same fallback.
        Extension(
            "daemon._framing",
            ["daemon/_framing.c"],
            extra_compile_args=["-O3", "-std=c99"],
            optional=True,
        ),
    ]
)
