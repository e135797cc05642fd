#!/bin/sh
# Tries the service on this machine, no CAN hardware, no root: in one private network
# namespace (unshare -rn: its own loopback, nothing reaches the host's network) it starts
# the emulated drives (drive-emulator on udp_multicast), `gimbal-rt run` with
# deploy/try-service.toml (the built-in defaults, the health limits at this rig's floor: see
# that file; the log in --log-dir), waits for its `ready` line, then runs an interactive
# shell there (or COMMAND), with .venv/bin on the PATH: `gimbal-rt status`, `gimbal-rt goal
# 1 1 0.5`, ... work as is.
# It prints the namespace's PID: from any other shell, `nsenter -t PID -U -n
# --preserve-credentials` joins it. On exit (the shell or COMMAND ends, Ctrl-C, SIGTERM) the
# service is stopped with SIGTERM (its controlled stop), then the emulator; the namespace
# goes with them. Exit status: COMMAND's (2: bad usage or the service did not come up).
#
# usage: deploy/try-service.sh [--config FILE] [--log-dir DIR] [--timeout S] [-- COMMAND...]
#   --config FILE  service configuration (default deploy/try-service.toml)
#   --log-dir DIR  MCAP logs and the processes' output (default ./gimbal-rt-log)
#   --timeout S    s to wait for the emulator and for the service's ready line (default 120)
set -eu

HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(dirname "$HERE")
CONFIG=$HERE/try-service.toml
LOGDIR=./gimbal-rt-log
TIMEOUT=120

usage() { sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; }
fail() { echo "try-service.sh: $*" >&2; exit 2; }

while [ $# -gt 0 ]; do
    case "$1" in
        --config) [ $# -ge 2 ] || fail "--config: expected a file"; CONFIG=$2; shift ;;
        --log-dir) [ $# -ge 2 ] || fail "--log-dir: expected a folder"; LOGDIR=$2; shift ;;
        --timeout) [ $# -ge 2 ] || fail "--timeout: expected seconds"; TIMEOUT=$2; shift ;;
        -h|--help) usage; exit 0 ;;
        --) shift; break ;;
        *) fail "unknown argument '$1' (see --help)" ;;
    esac
    shift
done
case "$TIMEOUT" in ''|*[!0-9]*) fail "--timeout: expected whole seconds, got '$TIMEOUT'" ;; esac
[ -f "$CONFIG" ] || fail "--config $CONFIG: no such file"

if [ "${TRY_SERVICE_INSIDE:-}" != 1 ]; then
    command -v unshare >/dev/null || fail "unshare (util-linux) is needed"
    mkdir -p "$LOGDIR" || fail "--log-dir $LOGDIR: cannot create"
    # absolute paths: the inner run may not start where this one did
    CONFIG=$(cd "$(dirname "$CONFIG")" && pwd)/$(basename "$CONFIG")
    LOGDIR=$(cd "$LOGDIR" && pwd)
    TRY_SERVICE_INSIDE=1 exec unshare -rn "$0" --config "$CONFIG" --log-dir "$LOGDIR" \
        --timeout "$TIMEOUT" -- "$@"
fi

# ---- inside the namespace: loopback up, multicast routed over it (udp_multicast's bus)
ip link set lo up
ip link set lo multicast on
ip route add 224.0.0.0/4 dev lo
if [ -x "$ROOT/.venv/bin/gimbal-rt" ]; then
    PATH=$ROOT/.venv/bin:$PATH
    export PATH
fi
command -v gimbal-rt >/dev/null || fail "gimbal-rt not found (make venv, or activate one)"

EMU_OUT=$LOGDIR/try-emulator.out
SVC_OUT=$LOGDIR/try-service.out
EMU=
SVC=
cleanup() {
    trap - EXIT INT TERM
    if [ -n "$SVC" ] && kill -0 "$SVC" 2>/dev/null; then
        kill -TERM "$SVC" 2>/dev/null || true
        i=0
        while kill -0 "$SVC" 2>/dev/null && [ $i -lt 50 ]; do sleep 0.1; i=$((i + 1)); done
        kill -KILL "$SVC" 2>/dev/null || true
    fi
    if [ -n "$EMU" ]; then kill -TERM "$EMU" 2>/dev/null || true; fi
    wait 2>/dev/null || true
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# wait_for FILE WORDS PID: WORDS in FILE within TIMEOUT s while PID lives
wait_for() {
    i=0
    while [ $i -lt $((TIMEOUT * 10)) ]; do
        grep -q "$2" "$1" 2>/dev/null && return 0
        kill -0 "$3" 2>/dev/null || return 1
        sleep 0.1
        i=$((i + 1))
    done
    return 1
}

drive-emulator -i udp_multicast >"$EMU_OUT" 2>&1 &
EMU=$!
wait_for "$EMU_OUT" "nodes 1 2 3" "$EMU" || { tail -5 "$EMU_OUT" >&2; fail "the emulator did not start (see $EMU_OUT)"; }
gimbal-rt run --config "$CONFIG" -i udp_multicast --log-dir "$LOGDIR" >"$SVC_OUT" 2>&1 &
SVC=$!
wait_for "$SVC_OUT" "^ready:" "$SVC" || { tail -5 "$SVC_OUT" >&2; fail "the service did not come up (see $SVC_OUT)"; }
grep "^ready:" "$SVC_OUT"
echo "try-service: namespace PID $$ (join it: nsenter -t $$ -U -n --preserve-credentials);" \
     "the service's output: $SVC_OUT; logs in $LOGDIR"

if [ $# -gt 0 ]; then
    set +e
    "$@"
    code=$?
    set -e
    exit $code
fi
echo "try-service: a shell in the namespace; 'exit' stops the service and the emulator"
trap ':' INT  # Ctrl-C is the shell's (a caught signal is reset in its children), not ours
set +e
"${SHELL:-/bin/sh}" -i
exit $?
