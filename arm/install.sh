#!/bin/bash
# The deployment of ihmpc on an ARM companion computer (Debian bookworm), as systemd/README.md
# gives it: the same commands, run by `make arm-check` inside an emulated root (arm/check.sh).
#
#   arm/install.sh packages      Debian packages (as root): Python, a C compiler, and on armhf
#                                the distribution's numpy and scipy (no armv7 wheels on PyPI)
#   arm/install.sh wheels        the wheels of the compiled parts, into $IHMPC_WHEELS: ihmpc
#                                (mpc._kernels) and, on armhf, daqp and pymavlink from sdists
#   arm/install.sh venv          the service's venv ($IHMPC_VENV), installed from those wheels
#   arm/install.sh test-deps     pytest and hypothesis in the venv (for the checks only)
#   arm/install.sh all           packages, wheels, venv
#
# Environment: IHMPC_SRC (the project's folder, default: this script's parent),
# IHMPC_VENV (default /opt/ihmpc/venv), IHMPC_WHEELS (default /var/cache/ihmpc/wheels),
# IHMPC_EXTRAS (extras of the install; default "piqp" on arm64, none on armhf),
# IHMPC_VALGRIND=1 (packages: valgrind too, for benchmarks/instructions.py).
set -euo pipefail

SRC=${IHMPC_SRC:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)}
VENV=${IHMPC_VENV:-/opt/ihmpc/venv}
WHEELS=${IHMPC_WHEELS:-/var/cache/ihmpc/wheels}
MACHINE=$(uname -m) # armv7l or aarch64 (any other machine is treated as aarch64: PyPI's wheels)

case "$MACHINE" in
    armv7l | armv8l) FLAVOUR=armhf ;;
    *) FLAVOUR=wheels ;;
esac
if [ "$FLAVOUR" = armhf ]; then
    EXTRAS=${IHMPC_EXTRAS-}
else
    EXTRAS=${IHMPC_EXTRAS-piqp}
fi

packages() {
    # The kernels (mpc/_kernels.c) and, on armhf, daqp's and pymavlink's sdists need a C
    # compiler and Python's headers; without build-essential the install still works on arm64
    # (the kernels are then absent: pure-Python fallback), not on armhf (daqp has no wheel).
    local list=(python3 python3-venv python3-dev build-essential ca-certificates)
    if [ "$FLAVOUR" = armhf ]; then
        # numpy 1.24.2, scipy 1.10.1, lxml 4.9 (pymavlink's) from the distribution.
        list+=(python3-numpy python3-scipy python3-lxml)
    fi
    if [ "${IHMPC_VALGRIND:-0}" = 1 ]; then
        list+=(valgrind)
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q
    apt-get install -y -q --no-install-recommends "${list[@]}"
}

new_venv() {
    if [ ! -x "$VENV/bin/python" ]; then
        if [ "$FLAVOUR" = armhf ]; then
            python3 -m venv --system-site-packages "$VENV" # Debian's numpy, scipy, lxml
        else
            python3 -m venv "$VENV"
        fi
    fi
}

wheels() {
    # A venv of its own for building, so the service's venv gets only what it runs.
    local build=${IHMPC_BUILD_VENV:-/opt/ihmpc/build-venv}
    if [ ! -x "$build/bin/python" ]; then
        python3 -m venv "$build"
    fi
    mkdir -p "$WHEELS"
    if [ "$FLAVOUR" = armhf ]; then
        # No armv7 wheels on PyPI: daqp's sdist (Cython, fetched by pip into its isolated
        # build environment) and pymavlink's (its dialects are generated at build time).
        # A wheel already in $WHEELS is taken as it is.
        "$build/bin/pip" wheel --no-deps --find-links "$WHEELS" -w "$WHEELS" \
            'daqp>=0.6' 'pymavlink>=2.4.40'
    fi
    # The project itself: the compiled kernels are in this wheel (ihmpc-*-linux_<machine>.whl).
    rm -f "$WHEELS"/ihmpc-*.whl
    "$build/bin/pip" wheel --no-deps -w "$WHEELS" "$SRC"
}

venv() {
    new_venv
    local wheel
    wheel=$(ls "$WHEELS"/ihmpc-*.whl)
    local spec=$wheel
    if [ -n "$EXTRAS" ]; then
        spec="$wheel[$EXTRAS]"
    fi
    local constraints=()
    if [ "$FLAVOUR" = armhf ]; then
        # Keep the distribution's numpy and scipy: without this pip's resolver takes the newest
        # pyulog (>= 1.0.2 asks for numpy >= 1.25) and builds numpy 2 from its sdist instead
        # of taking pyulog 1.0.1, which asks for any numpy.
        python3 -c 'import numpy, scipy; print(f"numpy=={numpy.__version__}\nscipy=={scipy.__version__}")' \
            >/tmp/ihmpc-debian-constraints.txt
        constraints=(-c /tmp/ihmpc-debian-constraints.txt)
    fi
    # --force-reinstall --no-deps first: the same version number with new contents is put in.
    "$VENV/bin/pip" install --force-reinstall --no-deps "$wheel"
    "$VENV/bin/pip" install "${constraints[@]}" --find-links "$WHEELS" "$spec"
    "$VENV/bin/python" -c 'import mpc._native as k; print("kernels:", k.description)'
}

test_deps() {
    "$VENV/bin/pip" install 'pytest>=8' 'hypothesis>=6.100'
}

case "${1:-all}" in
    packages) packages ;;
    wheels) wheels ;;
    venv) venv ;;
    test-deps) test_deps ;;
    all) packages && wheels && venv ;;
    *)
        echo "usage: $0 packages|wheels|venv|test-deps|all" >&2
        exit 2
        ;;
esac
