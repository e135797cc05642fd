#!/bin/sh
# Installs gimbal-rt on a gateway PC (Debian/Ubuntu with systemd), from this source tree:
#   - system user and group `gimbal` (no login, no home);
#   - a virtual environment in $PREFIX/.venv with the package (PREFIX=/opt/gimbal-rt);
#   - the default configuration in /etc/gimbal-rt/ (gimbal-rt.toml, zenoh/*.json5), never
#     overwriting a file that is already there (the new one goes beside it as *.dist); the
#     site files among them are templates without a password (gimbal-rt zenoh-credentials);
#   - the systemd units and the log-retention rule, then enables gimbal-rt.service
#     (with --bench also the vcan0 interface and the emulated drives).
# Safe to run again: every step checks first and only does what is missing or changed.
# --dry-run prints each command instead of running it and changes nothing.
#
# usage: sudo deploy/install.sh [--bench] [--dry-run] [--no-enable]
set -eu

PREFIX=/opt/gimbal-rt
ETC=/etc/gimbal-rt
UNITDIR=/etc/systemd/system
TMPFILESDIR=/etc/tmpfiles.d
PYTHON=${PYTHON:-python3}
DRY=0
BENCH=0
ENABLE=1

usage() { sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) DRY=1 ;;
        --bench) BENCH=1 ;;
        --no-enable) ENABLE=0 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: error: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

SRC=$(cd "$(dirname "$0")/.." && pwd)
DEPLOY="$SRC/deploy"

# run CMD...: print it (dry run) or run it, echoed, stopping at the first failure
run() {
    if [ "$DRY" = 1 ]; then
        echo "would run: $*"
    else
        echo "+ $*"
        "$@"
    fi
}

# put SRC DEST MODE [config]: copy unless DEST already has the same content; a config file
# that differs is never overwritten: the shipped version is installed beside it as DEST.dist
put() {
    if [ -f "$2" ] && cmp -s "$1" "$2"; then
        echo "up to date: $2"
    elif [ -f "$2" ] && [ "${4:-}" = config ]; then
        echo "kept (edited): $2; the shipped version goes to $2.dist"
        run install -m "$3" -o root -g gimbal "$1" "$2.dist"
    else
        run install -m "$3" -o root -g "$([ "${4:-}" = config ] && echo gimbal || echo root)" \
            "$1" "$2"
    fi
}

for f in gimbal-rt.service drive-emulator.service gimbal-vcan.service gimbal-rt.tmpfiles.conf \
         gimbal-rt.toml zenoh/service-local.json5; do
    [ -f "$DEPLOY/$f" ] || { echo "install.sh: error: $DEPLOY/$f is missing" >&2; exit 2; }
done
if [ "$DRY" = 0 ] && [ "$(id -u)" != 0 ]; then
    echo "install.sh: error: must run as root (or use --dry-run)" >&2
    exit 2
fi
command -v "$PYTHON" >/dev/null || { echo "install.sh: error: $PYTHON not found" >&2; exit 2; }

echo "== user and group gimbal"
if getent passwd gimbal >/dev/null; then
    echo "exists: user gimbal"
else
    run useradd --system --user-group --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin --comment "gimbal-rt service" gimbal
fi

echo "== package in $PREFIX/.venv"
run install -d -m 0755 "$PREFIX"
if [ -x "$PREFIX/.venv/bin/python" ]; then
    echo "exists: $PREFIX/.venv"
else
    run "$PYTHON" -m venv "$PREFIX/.venv"
fi
# a regular (not editable) install: the service must not depend on this source tree
run "$PREFIX/.venv/bin/python" -m pip install --quiet --upgrade "$SRC"
run install -d -m 0755 "$PREFIX/share/deploy"
put "$DEPLOY/README.md" "$PREFIX/share/deploy/README.md" 0644

echo "== configuration in $ETC"
run install -d -m 0750 -o root -g gimbal "$ETC" "$ETC/zenoh"
put "$DEPLOY/gimbal-rt.toml" "$ETC/gimbal-rt.toml" 0640 config
for f in "$DEPLOY"/zenoh/*.json5; do
    put "$f" "$ETC/zenoh/$(basename "$f")" 0640 config
done
echo "note: zenoh/service-site.json5, operator-site.json5, router.json5 are templates with a" \
     "placeholder password (refused at start): write a site's with" \
     "'$PREFIX/.venv/bin/gimbal-rt zenoh-credentials' (deploy/README.md)"

echo "== systemd units"
for u in gimbal-rt.service drive-emulator.service gimbal-vcan.service; do
    put "$DEPLOY/$u" "$UNITDIR/$u" 0644
done
put "$DEPLOY/gimbal-rt.tmpfiles.conf" "$TMPFILESDIR/gimbal-rt.conf" 0644

if [ -d /run/systemd/system ]; then
    run systemctl daemon-reload
    run systemd-tmpfiles --create "$TMPFILESDIR/gimbal-rt.conf"
    if [ "$ENABLE" = 1 ]; then
        if [ "$BENCH" = 1 ]; then
            run systemctl enable gimbal-vcan.service drive-emulator.service
        fi
        run systemctl enable gimbal-rt.service
    fi
    echo "done: start with 'systemctl start gimbal-rt', follow with 'journalctl -u gimbal-rt -f'"
else
    echo "note: systemd is not running here (not PID 1): units in place, not enabled"
fi
