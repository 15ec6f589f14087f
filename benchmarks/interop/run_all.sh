#!/usr/bin/env bash
# The three interoperability checks one after the other (docs/interop.md), each one's output in
# OUT/<check>.txt and its files (SITL logs, tap.log, client logs) in OUT/<check>/.
#
#   benchmarks/interop/run_all.sh [OUT] [-- extra arguments for every check, e.g. --sitl-rev HEAD]
#
# OUT defaults to a new /tmp/interop-XXXXXX folder.
#
# GRPC_PYTHON=/path/to/venv/bin/python also runs mavsdk_check.py --api grpc with that interpreter
# (a venv with mavsdk-grpc and pymavlink; docs/interop.md). Exit status: the number of checks that
# did not pass. The checks run one at a time: the SITL runs in real time and shares the CPU.
set -u
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
py="$repo/.venv/bin/python"
if [ $# -gt 0 ] && [ "$1" != "--" ]; then out="$1"; shift; else out="$(mktemp -d /tmp/interop-XXXXXX)"; fi
[ "${1:-}" = "--" ] && shift
mkdir -p "$out"
failed=0
run() {  # name, interpreter, script, args...
  local name="$1" interp="$2" script="$3"
  shift 3
  echo "== $name: $interp $script $* --keep $out/$name" | tee "$out/$name.txt"
  "$interp" "$here/$script" "$@" --keep "$out/$name" 2>&1 | tee -a "$out/$name.txt"
  local rc=${PIPESTATUS[0]}
  echo "== $name: exit status $rc" | tee -a "$out/$name.txt"
  [ "$rc" -eq 0 ] || failed=$((failed + 1))
}
date -u +"== %Y-%m-%d %H:%M:%S UTC, results in $out" | tee "$out/date.txt"
run mavsdk "$py" mavsdk_check.py "$@"
if [ -n "${GRPC_PYTHON:-}" ]; then
  run mavsdk_grpc "$GRPC_PYTHON" mavsdk_check.py --api grpc "$@"
fi
run mavproxy "$py" mavproxy_check.py "$@"
run tlog "$py" tlog_tools.py "$@"
exit "$failed"
