#!/bin/bash
# make arm-check ARCH=armhf|arm64: install and run ihmpc in an emulated Debian bookworm root.
#
# Steps, each timed, one summary line each (docs/arm.md):
#   host       qemu-user-static, binfmt-support, debootstrap present; binfmt_misc registered
#   root       debootstrap --variant=minbase bookworm (cached in .cache/arm/ARCH/root)
#   packages   arm/install.sh packages inside the root (the deployment guide's apt-get line)
#   source     the project copied in: `git archive HEAD`, arm/ from the working tree, then
#              the paths in ARM_OVERLAY from the working tree and the patch ARM_PATCH (if set)
#   wheels     arm/install.sh wheels (daqp and pymavlink cached; ihmpc rebuilt every run)
#   venv       arm/install.sh venv, then test-deps (pytest, hypothesis)
#   tests-mpc  pytest tests/mpc (the installed package: python -P, no checkout on sys.path)
#   tests-daemon  pytest on the daemon's unit tests (DAEMON_TESTS below)
#   bench      ihmpc bench mpc --json
#   fly        ihmpc fly --scenario hover --lockstep --duration 5 --json
#   callgrind  benchmarks/instructions.py --scenarios hover,setpoint_shift (ARM_CALLGRIND=0: skip)
#
# arm/check.sh ARCH run 'COMMAND' runs COMMAND in the cached root instead of the steps.
# Environment: ARM_CACHE (default .cache/arm/ARCH), ARM_OVERLAY, ARM_PATCH, ARM_QEMU_CPU,
# ARM_CALLGRIND (1 default on armhf, 0 on arm64), ARM_CALLGRIND_TICKS (default 600),
# ARM_MIRROR (default http://deb.debian.org/debian).
set -uo pipefail

ARCH=${1:-}
# The emulated CPU: the paper's Cortex-A9 (ARMv7-A, NEON, VFPv3) and a Raspberry Pi 4's
# Cortex-A72 (ARMv8-A, no SVE), not qemu's default "max" CPU, so that numpy and BLAS pick the
# kernels they would pick on such a board (and no slow SVE emulation on arm64).
case "$ARCH" in
    armhf) QEMU=arm CPU=${ARM_QEMU_CPU:-cortex-a9} ;;
    arm64) QEMU=aarch64 CPU=${ARM_QEMU_CPU:-cortex-a72} ;;
    *)
        echo "usage: $0 armhf|arm64" >&2
        exit 2
        ;;
esac

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
CACHE=${ARM_CACHE:-$REPO/.cache/arm/$ARCH}
mkdir -p "$CACHE"
CACHE=$(cd "$CACHE" && pwd)
ROOT=$CACHE/root
LOGS=$CACHE/logs
MIRROR=${ARM_MIRROR:-http://deb.debian.org/debian}
# arm64: off by default, bookworm's valgrind 3.19 for arm64 aborts reading the unwind tables
# of numpy's wheel (readdwarf.c assertion; docs/arm.md).
if [ "$ARCH" = armhf ]; then
    CALLGRIND=${ARM_CALLGRIND:-1}
else
    CALLGRIND=${ARM_CALLGRIND:-0}
fi
CALLGRIND_TICKS=${ARM_CALLGRIND_TICKS:-600} # instructions.py's default; 0: every bench tick
SRC=/opt/ihmpc/src # inside the root
VENV=/opt/ihmpc/venv
SUMMARY=$REPO/arm/summary.py
OUT=$ROOT/tmp/ihmpc-out # the steps' JSON, inside the root (/tmp/ihmpc-out there)
# The daemon's unit tests: everything in tests/daemon but the end-to-end flights against the
# SITL (test_e2e_sitl.py, test_can_e2e.py: two processes flying for tens of seconds each, the
# lockstep flight step covers that path) and test_daemon_live.py (hundreds of start/stop
# cycles of the real daemon under a 1 kHz ODOMETRY flood on a pty: a load test whose bounds
# are wall-clock ones). test_systemd.py skips where systemd-analyze is absent (minbase root).
DAEMON_TESTS=$(cd "$REPO" && ls tests/daemon/test_*.py | grep -v -e test_e2e_sitl.py \
    -e test_can_e2e.py -e test_daemon_live.py | tr '\n' ' ')

mkdir -p "$LOGS"
RESULTS=$LOGS/steps.tsv
FAILED=0
START=$(date +%s)

say() { printf 'arm-check %s: %s\n' "$ARCH" "$*"; }

# step NAME DETAIL-KIND COMMAND...: runs COMMAND with its output in logs/NAME.log, then one
# line: name, ok/FAIL, seconds, load average, and what summary.py reads from the log.
step() {
    local name=$1 kind=$2
    shift 2
    local t0 t1 rc status detail load
    t0=$(date +%s.%N)
    "$@" >"$LOGS/$name.log" 2>&1
    rc=$?
    t1=$(date +%s.%N)
    status=ok
    [ $rc -eq 0 ] || status=FAIL
    load=$(cut -d' ' -f1 /proc/loadavg)
    cp "$OUT"/*.json "$LOGS"/ 2>/dev/null
    detail=$(python3 "$SUMMARY" "$kind" "$LOGS/$name.log" "$LOGS" 2>&1 | tail -n 1)
    [ $rc -eq 0 ] || detail="exit $rc; $detail; log $LOGS/$name.log"
    printf '%s\t%s\t%s\t%s\t%s\n' "$name" "$status" "$(awk "BEGIN { printf \"%.1f\", $t1 - $t0 }")" "$load" \
        "$detail" >>"$RESULTS"
    python3 "$SUMMARY" line "$ARCH" "$(tail -n 1 "$RESULTS")"
    if [ $rc -ne 0 ]; then
        FAILED=1
        tail -n 15 "$LOGS/$name.log" | sed 's/^/    /'
    fi
    return $rc
}

finish() {
    unmount_root
    local total=$(($(date +%s) - START))
    python3 "$SUMMARY" table "$ARCH" "$RESULTS" "$total"
}

# --- host ------------------------------------------------------------------------------------

host() {
    local missing=()
    command -v "qemu-$QEMU-static" >/dev/null || missing+=(qemu-user-static)
    command -v update-binfmts >/dev/null || missing+=(binfmt-support)
    command -v debootstrap >/dev/null || missing+=(debootstrap)
    if [ ${#missing[@]} -gt 0 ]; then
        if [ "$(id -u)" != 0 ]; then
            echo "as root: apt-get install ${missing[*]}" >&2
            return 1
        fi
        DEBIAN_FRONTEND=noninteractive apt-get update -q &&
            DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}" || return 1
    fi
    [ "$(id -u)" = 0 ] || {
        echo "arm-check needs root (debootstrap, chroot, mounts)" >&2
        return 1
    }
    if [ ! -e /proc/sys/fs/binfmt_misc/status ]; then
        mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc || return 1
    fi
    if [ ! -e "/proc/sys/fs/binfmt_misc/qemu-$QEMU" ]; then
        update-binfmts --enable "qemu-$QEMU" || return 1
    fi
    grep -q '^enabled' "/proc/sys/fs/binfmt_misc/qemu-$QEMU" || return 1
    # Flag F: the interpreter is opened when registered, so it works inside the chroot
    # without a copy of qemu there.
    grep -q '^flags:.*F' "/proc/sys/fs/binfmt_misc/qemu-$QEMU" || {
        echo "binfmt qemu-$QEMU lacks flag F (fix-binary): qemu must be copied into the root" >&2
        return 1
    }
    "qemu-$QEMU-static" --version | head -n 1
    echo "host: $(uname -m), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg);" \
        "qemu-$QEMU $("qemu-$QEMU-static" --version | head -n 1 | cut -d' ' -f3), CPU $CPU"
}

# --- the root --------------------------------------------------------------------------------

MOUNTED=()

mount_root() {
    local d
    for d in proc sys dev dev/pts var/cache/ihmpc/wheels root/.cache/pip; do
        mkdir -p "$ROOT/$d"
    done
    mkdir -p "$CACHE/wheels" "$CACHE/pip"
    mountpoint -q "$ROOT/proc" || { mount -t proc proc "$ROOT/proc" && MOUNTED+=("$ROOT/proc"); }
    mountpoint -q "$ROOT/sys" || { mount -t sysfs sysfs "$ROOT/sys" && MOUNTED+=("$ROOT/sys"); }
    mountpoint -q "$ROOT/dev" || { mount --bind /dev "$ROOT/dev" && MOUNTED+=("$ROOT/dev"); }
    mountpoint -q "$ROOT/dev/pts" || {
        mount --bind /dev/pts "$ROOT/dev/pts" && MOUNTED+=("$ROOT/dev/pts")
    }
    mountpoint -q "$ROOT/var/cache/ihmpc/wheels" || {
        mount --bind "$CACHE/wheels" "$ROOT/var/cache/ihmpc/wheels" &&
            MOUNTED+=("$ROOT/var/cache/ihmpc/wheels")
    }
    mountpoint -q "$ROOT/root/.cache/pip" || {
        mount --bind "$CACHE/pip" "$ROOT/root/.cache/pip" && MOUNTED+=("$ROOT/root/.cache/pip")
    }
    # The host's CA bundle (this network's HTTPS goes through a proxy with its own CA), apart
    # from the root's own ca-certificates so that update-ca-certificates does not replace it.
    cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ihmpc-host-ca.crt"
    cp /etc/resolv.conf "$ROOT/etc/resolv.conf" 2>/dev/null || true
}

unmount_root() {
    local i
    for ((i = ${#MOUNTED[@]} - 1; i >= 0; i--)); do
        umount "${MOUNTED[$i]}" 2>/dev/null || umount -l "${MOUNTED[$i]}"
    done
    MOUNTED=()
}

# in_root COMMAND...: COMMAND inside the root, a clean environment.
in_root() {
    QEMU_CPU=$CPU chroot "$ROOT" /usr/bin/env -i QEMU_CPU="$CPU" \
        PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        HOME=/root LANG=C.UTF-8 TERM=dumb \
        PIP_CERT=/etc/ihmpc-host-ca.crt SSL_CERT_FILE=/etc/ihmpc-host-ca.crt \
        PIP_DEFAULT_TIMEOUT=180 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_PROGRESS_BAR=off \
        IHMPC_SRC=$SRC IHMPC_VENV=$VENV IHMPC_WHEELS=/var/cache/ihmpc/wheels \
        ${IHMPC_EXTRAS+IHMPC_EXTRAS=$IHMPC_EXTRAS} IHMPC_VALGRIND=$CALLGRIND \
        "$@"
}

make_root() {
    if [ -f "$ROOT/.ihmpc-debootstrap" ]; then
        echo "cached: $ROOT ($(du -sh --exclude=./proc --exclude=./sys --exclude=./dev \
            "$ROOT" 2>/dev/null | cut -f1))"
        return 0
    fi
    rm -rf "$ROOT"
    debootstrap --arch="$ARCH" --variant=minbase bookworm "$ROOT" "$MIRROR" || return 1
    touch "$ROOT/.ihmpc-debootstrap"
    echo "built: $ROOT"
}

packages() {
    # Redone when install.sh's package list changes (its packages() function is the key).
    local key
    key=$(sed -n '/^packages() {/,/^}/p' "$REPO/arm/install.sh" | sha256sum | cut -c1-16)
    key="$key-valgrind$CALLGRIND"
    if [ "$(cat "$ROOT/.ihmpc-packages" 2>/dev/null)" = "$key" ]; then
        echo "cached: packages $key"
    else
        cp "$REPO/arm/install.sh" "$ROOT/tmp/ihmpc-install.sh"
        in_root /bin/bash /tmp/ihmpc-install.sh packages || return 1
        echo "$key" >"$ROOT/.ihmpc-packages"
    fi
    in_root /usr/bin/python3 -c 'import sys, platform, sysconfig
print("python", platform.python_version(), platform.machine(), sysconfig.get_platform(),
      "pointer", 8 * (sys.maxsize.bit_length() + 1) // 8, "bits")
try:
    import numpy, scipy
    print("debian numpy", numpy.__version__, "scipy", scipy.__version__)
except ImportError:
    pass'
}

source_tree() {
    local dest=$ROOT$SRC
    rm -rf "$dest"
    mkdir -p "$dest"
    (cd "$REPO" && git archive --format=tar HEAD) | tar -x -C "$dest" || return 1
    echo "git archive HEAD ($(cd "$REPO" && git rev-parse --short HEAD))"
    rm -rf "$dest/arm"
    cp -a "$REPO/arm" "$dest/arm"
    echo "arm/ from the working tree"
    local p
    for p in ${ARM_OVERLAY:-}; do
        mkdir -p "$(dirname "$dest/$p")"
        cp -a "$REPO/$p" "$dest/$p" || return 1
        echo "overlay: $p from the working tree"
    done
    if [ -n "${ARM_PATCH:-}" ]; then
        if patch -p1 -d "$dest" --dry-run -R -s -f <"$ARM_PATCH" >/dev/null 2>&1; then
            echo "patch: $ARM_PATCH already in HEAD"
        else
            patch -p1 -d "$dest" --no-backup-if-mismatch <"$ARM_PATCH" || return 1
            echo "patch: $ARM_PATCH applied"
        fi
    fi
    # The floors the install asks for, and the extras: the summary line.
    echo "$(sed -n '/^dependencies = \[/,/^]/p' "$dest/pyproject.toml" |
        grep -oE '"(numpy|scipy|piqp|daqp)[^"]*"' | tr -d '"' | tr '\n' ' ')extras:" \
        "$(sed -n '/^\[project.optional-dependencies\]/,/^\[/p' "$dest/pyproject.toml" |
            grep -oE '^[a-z]+ =' | tr -d ' =' | tr '\n' ' ')"
}

pytest_in_root() {
    # -P: the checkout is not put on sys.path, so the tests import the installed package
    # (its compiled kernels), as the service runs it; the test files and data are the copy's.
    in_root /bin/sh -c "cd $SRC && exec $VENV/bin/python -P -m pytest -p no:cacheprovider -q $*"
}

in_tmp() {
    in_root /bin/sh -c "cd /tmp && exec $*"
}

# --- the run ---------------------------------------------------------------------------------

if [ "${2:-}" = run ]; then
    # arm/check.sh ARCH run 'COMMAND': COMMAND in the cached root (mounted as for the steps),
    # for a look by hand, e.g. 'cd /opt/ihmpc/src && /opt/ihmpc/venv/bin/python -P -m pytest ...'.
    [ -f "$ROOT/.ihmpc-debootstrap" ] || {
        echo "no root yet: make arm-check ARCH=$ARCH first" >&2
        exit 1
    }
    trap unmount_root EXIT
    trap 'exit 130' INT TERM
    mount_root || exit 1
    in_root /bin/bash -c "${3:?the command}"
    exit $?
fi

rm -f "$LOGS"/*.log "$LOGS"/*.json
: >"$RESULTS"
trap finish EXIT
trap 'exit 130' INT TERM

say "cache $CACHE"
step host text host || exit 1
step root text make_root || exit 1
mount_root || exit 1
step packages text packages || exit 1
step source text source_tree || exit 1
step wheels wheels in_root /bin/bash $SRC/arm/install.sh wheels || exit 1
step venv venv in_root /bin/bash -c "$SRC/arm/install.sh venv && $SRC/arm/install.sh test-deps \
    && cd /tmp && $VENV/bin/python $SRC/arm/versions.py" ||
    exit 1
step tests-mpc pytest pytest_in_root tests/mpc
# shellcheck disable=SC2086 # a list of files
step tests-daemon pytest pytest_in_root $DAEMON_TESTS
mkdir -p "$OUT" && rm -f "$OUT"/*.json
step bench bench in_tmp "$VENV/bin/ihmpc bench mpc --json >/tmp/ihmpc-out/bench.json"
step fly fly in_tmp "$VENV/bin/ihmpc fly --scenario hover --lockstep --duration 5 \
    --json /tmp/ihmpc-out/fly.json"
if [ "$CALLGRIND" = 1 ]; then
    # instructions.py puts its own checkout first on sys.path (ROOT = the script's parent's
    # parent): run a copy from outside the checkout, so the installed package is measured.
    rm -rf "$ROOT/tmp/ihmpc-bench" && mkdir -p "$ROOT/tmp/ihmpc-bench" &&
        cp -a "$ROOT$SRC/benchmarks" "$ROOT/tmp/ihmpc-bench/"
    step callgrind callgrind in_tmp "$VENV/bin/python -P \
        /tmp/ihmpc-bench/benchmarks/instructions.py --scenarios hover,setpoint_shift \
        --ticks $CALLGRIND_TICKS --json /tmp/ihmpc-out/callgrind.json"
fi
exit $FAILED
