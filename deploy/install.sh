#!/usr/bin/env bash
# Install the wheelchair stack on the wheelchair laptop, idempotently: system users, the source
# in /opt/wheelchair/src, a venv in /opt/wheelchair/venv (requirements.lock, hash-checked: no
# bench extra), /etc/wheelchair (environment file, configs, TLS certificates and per-node Zenoh
# configs), the systemd units, enabled.
#
#   sudo deploy/install.sh [--dry-run] [--router-san HOSTS] [--no-enable] [--start]
#
# Running it again upgrades the source and the venv and keeps everything else: an existing
# environment file or config is never overwritten (a changed template lands beside it as
# *.new), the CA and the node certificates are kept (missing ones are issued). The CA and the
# router's access rules are bound to WHEELCHAIR_ROBOT of /etc/wheelchair/perception.env; for
# another robot id, or to revoke a lost key, move /etc/wheelchair/certs away and run it again.
#
# Options:
#   --dry-run          print what would be done, change nothing
#   --root DIR         install into DIR as a filesystem root (staging, tests): users are made
#                      with systemd-sysusers --root, units enabled with systemctl --root, no
#                      chown; the Zenoh configs then name paths under DIR
#   --skip-venv        do not create or update the venv (tests; an existing venv is kept)
#   --python PY        the Python that makes the venv and issues the certificates (python3)
#   --router-san LIST  extra comma-separated names/IPs in the router's certificate: how LAN
#                      dashboards reach this laptop, e.g. 192.168.1.20,wheelchair.local
#   --no-enable        install the units without enabling them
#   --start            start wheelchair.target at the end
#   --enroll           teaching new objects from the dashboard page: the dashboard's drop-in
#                      (write access to /var/lib/wheelchair, more memory), the state folder
#                      setgid group wheelchair, and the page's token /etc/wheelchair/dashboard.token
set -euo pipefail

SRC_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DRY_RUN=0
ROOT=""
SKIP_VENV=0
PYTHON=python3
ROUTER_SAN=""
ENABLE=1
START=0
ENROLL=0

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY_RUN=1 ;;
    --root) ROOT="${2:?--root needs a directory}"; shift ;;
    --skip-venv) SKIP_VENV=1 ;;
    --python) PYTHON="${2:?--python needs a path}"; shift ;;
    --router-san) ROUTER_SAN="${2:?--router-san needs a list}"; shift ;;
    --no-enable) ENABLE=0 ;;
    --start) START=1 ;;
    --enroll) ENROLL=1 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

[ -n "$ROOT" ] && ROOT="$(realpath -m "$ROOT")"
PREFIX="$ROOT/opt/wheelchair"
SRC="$PREFIX/src"
VENV="$PREFIX/venv"
ETC="$ROOT/etc/wheelchair"
CERTS="$ETC/certs"
STATE="$ROOT/var/lib/wheelchair"
UNIT_DIR="$ROOT/etc/systemd/system"
SYSUSERS="$ROOT/etc/sysusers.d/wheelchair.conf"
SERVICES=(router capture perception controller dashboard)
NODES="router,capture,perception,controller,dashboard,joystick,base"

say() { echo "install.sh: $*"; }
# Every change goes through run: printed, and executed unless --dry-run.
run() {
  echo "+ $*"
  if [ "$DRY_RUN" = 0 ]; then "$@"; fi
}
# Install FILE to DEST with MODE unless DEST exists; a different template goes to DEST.new.
install_config() {
  local file="$1" dest="$2" mode="$3"
  if [ ! -e "$dest" ]; then
    run install -m "$mode" "$file" "$dest"
  elif cmp -s "$file" "$dest"; then
    say "$dest is up to date"
  else
    say "$dest exists and differs from the template: kept; template written to $dest.new"
    run install -m "$mode" "$file" "$dest.new"
  fi
}
write_json_if_missing() {
  local dest="$1"
  if [ -e "$dest" ]; then
    say "$dest exists, kept"
  else
    echo "+ echo '{}' > $dest"
    if [ "$DRY_RUN" = 0 ]; then echo '{}' > "$dest"; chmod 0644 "$dest"; fi
  fi
}

# --- preflight -------------------------------------------------------------------------------
if [ "$DRY_RUN" = 0 ] && [ -z "$ROOT" ] && [ "$(id -u)" != 0 ]; then
  echo "install.sh: run as root (or with --dry-run / --root DIR)" >&2
  exit 1
fi
for cmd in "$PYTHON" openssl install tar; do
  command -v "$cmd" >/dev/null || { echo "install.sh: $cmd is required" >&2; exit 1; }
done
# requirements.lock is resolved for Python 3.11 and newer (make lock's LOCK_PYTHON).
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || { echo "install.sh: $PYTHON must be Python 3.11 or newer (requirements.lock)" >&2; exit 1; }
say "source $SRC_DIR → $PREFIX${ROOT:+ (root $ROOT)}"
[ "$DRY_RUN" = 1 ] && say "dry run: nothing is changed"

# --- users -----------------------------------------------------------------------------------
run install -D -m 0644 "$SRC_DIR/deploy/systemd/wheelchair.sysusers" "$SYSUSERS"
if command -v systemd-sysusers >/dev/null; then
  run systemd-sysusers ${ROOT:+--root="$ROOT"} "$SYSUSERS"
elif [ -z "$ROOT" ]; then
  getent group wheelchair >/dev/null || run groupadd --system wheelchair
  for s in "${SERVICES[@]}"; do
    id "wheelchair-$s" >/dev/null 2>&1 || run useradd --system --no-create-home \
      --home-dir /nonexistent --shell /usr/sbin/nologin --groups wheelchair "wheelchair-$s"
  done
  getent group plugdev >/dev/null && run usermod -aG plugdev wheelchair-capture
else
  say "no systemd-sysusers: users not made under --root"
fi

# --- source and venv ---------------------------------------------------------------------------
run install -d -m 0755 "$PREFIX"
run rm -rf "$SRC.new"
run install -d -m 0755 "$SRC.new"
echo "+ tar -C $SRC_DIR -c . (without .git, .venv, caches, out) | tar -C $SRC.new -x"
if [ "$DRY_RUN" = 0 ]; then
  tar -C "$SRC_DIR" --exclude=./.git --exclude=./.venv --exclude=./out --exclude=./.cache \
    --exclude='*.egg-info' --exclude=__pycache__ --exclude=.mypy_cache --exclude=.ruff_cache \
    --exclude=.pytest_cache --exclude=.hypothesis -cf - . | tar -C "$SRC.new" -xf -
fi
run rm -rf "$SRC"
run mv "$SRC.new" "$SRC"
if [ "$SKIP_VENV" = 1 ]; then
  say "--skip-venv: the venv is not created or updated"
else
  if [ ! -x "$VENV/bin/python" ]; then
    run "$PYTHON" -m venv "$VENV"
  else
    say "venv $VENV exists, updating it"
  fi
  # The hash-checked lock (the runtime without the bench extra, and the build backend), then the
  # package itself, resolving nothing: the chair runs the versions the tests ran. A regular (not
  # editable) install: the services run the installed copy.
  run "$VENV/bin/python" -m pip install --quiet --require-hashes -r "$SRC/requirements.lock"
  run "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation "$SRC"
fi

# --- configuration -----------------------------------------------------------------------------
run install -d -m 0755 "$ETC" "$STATE"
install_config "$SRC_DIR/deploy/systemd/perception.env" "$ETC/perception.env" 0644
write_json_if_missing "$ETC/serve.json"
write_json_if_missing "$ETC/controller.json"
# The camera's pose on the chair ({} = CameraMount's defaults: 1.0 m high, 10° down): measure
# and edit it; the capture unit passes it (WHEELCHAIR_CAPTURE), the controller needs it.
write_json_if_missing "$ETC/mount.json"
[ -e "$STATE/model" ] || say "no model in $STATE/model yet: copy one (perception train … --out)"
if [ "$ENROLL" = 1 ]; then
  # The dashboard writes models here and the service reads them: group wheelchair, setgid so
  # that what is made inside keeps the group (the drop-in's UMask 0027 keeps it group-readable).
  run chmod 2775 "$STATE"
  if [ -z "$ROOT" ]; then run chgrp wheelchair "$STATE"; fi
  TOKEN="$ETC/dashboard.token"
  if [ -e "$TOKEN" ]; then
    say "$TOKEN exists, kept"
  else
    echo "+ (a random token) > $TOKEN"
    if [ "$DRY_RUN" = 0 ]; then
      (umask 0077 && "$PYTHON" -c 'import secrets; print(secrets.token_urlsafe(32))' > "$TOKEN")
    fi
  fi
  if [ -z "$ROOT" ]; then
    run chown root:wheelchair-dashboard "$TOKEN"
    run chmod 0640 "$TOKEN"
  fi
fi

# --- certificates --------------------------------------------------------------------------------
# Idempotent: keeps the CA and the existing certificates, issues missing ones, rewrites the
# per-node Zenoh configs from the templates. The router's access rules are bound to the robot
# id the units run with (WHEELCHAIR_ROBOT of the installed environment file).
ENV_FILE="$ETC/perception.env"
[ -e "$ENV_FILE" ] || ENV_FILE="$SRC_DIR/deploy/systemd/perception.env"
ROBOT="$(sed -n 's/^WHEELCHAIR_ROBOT=//p' "$ENV_FILE" | tail -n 1)"
[ -n "$ROBOT" ] || { echo "install.sh: no WHEELCHAIR_ROBOT in $ENV_FILE" >&2; exit 1; }
say "robot id $ROBOT (from $ENV_FILE)"
# The installed package makes the certificates (with --skip-venv: the --python given, which
# must have it installed).
CERTS_PY="$VENV/bin/python"
[ -x "$CERTS_PY" ] || CERTS_PY="$PYTHON"
CERTS_CMD=("$CERTS_PY" -m wheelchair_perception.service.certs init "$CERTS" --nodes "$NODES" --robot "$ROBOT"
           --templates "$SRC/deploy/zenoh" --log-level WARNING)
[ -n "$ROUTER_SAN" ] && CERTS_CMD+=(--router-san "$ROUTER_SAN")
echo "+ (cd $SRC && ${CERTS_CMD[*]})"
if [ "$DRY_RUN" = 0 ]; then (cd "$SRC" && "${CERTS_CMD[@]}" >/dev/null); fi
if [ -z "$ROOT" ]; then
  # Each service reads its own key only; the CA key stays root's (move it offline).
  run chgrp wheelchair "$CERTS"
  run chmod 0750 "$CERTS"
  for s in "${SERVICES[@]}"; do
    run chown "wheelchair-$s:root" "$CERTS/$s.key"
    run chmod 0400 "$CERTS/$s.key"
  done
else
  say "--root: certificate ownership not set (the users live in $ROOT)"
fi
say "keep $CERTS/ca.key offline once every node has its certificate"

# --- units -------------------------------------------------------------------------------------
run install -d -m 0755 "$UNIT_DIR"
for unit in "$SRC_DIR"/deploy/systemd/*.service "$SRC_DIR"/deploy/systemd/wheelchair.target; do
  run install -m 0644 "$unit" "$UNIT_DIR/$(basename "$unit")"
done
DROPIN="$UNIT_DIR/wheelchair-dashboard.service.d/enroll.conf"
if [ "$ENROLL" = 1 ]; then
  run install -d -m 0755 "$(dirname "$DROPIN")"
  run install -m 0644 "$SRC_DIR/deploy/systemd/enroll/wheelchair-dashboard-enroll.conf" "$DROPIN"
elif [ -e "$DROPIN" ]; then
  say "$DROPIN kept (enrolment from the page stays on; remove it to turn it off)"
fi
SYSTEMCTL=(systemctl ${ROOT:+--root="$ROOT"})
if command -v systemctl >/dev/null; then
  [ -z "$ROOT" ] && run systemctl daemon-reload
  if [ "$ENABLE" = 1 ]; then
    run "${SYSTEMCTL[@]}" enable wheelchair.target "${SERVICES[@]/#/wheelchair-}"
  fi
  if [ "$START" = 1 ] && [ -z "$ROOT" ]; then
    run systemctl start wheelchair.target
  fi
else
  say "no systemctl: units installed, not enabled"
fi
say "done; start with: systemctl start wheelchair.target; logs: journalctl -u 'wheelchair-*' -f"
