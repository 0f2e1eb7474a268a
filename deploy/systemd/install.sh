#!/bin/sh
# Install agentd and its systemd units on one machine of a fleet, from a copy of this
# repository on that machine (run as root from anywhere):
#
#   deploy/systemd/install.sh router          # fleet-router: agentd-router + agentd-record, enabled
#   deploy/systemd/install.sh agent a1        # drone-a1: agentd@.service and /etc/agentd/a1.toml (not enabled)
#
# What it does, in order (every step can be done by hand the same way):
#   1. the system user and group `agentd` (no login, no home);
#   2. a virtual environment /opt/agentd/venv with this repository installed (pip; set
#      PIP_NO_INDEX=1 PIP_FIND_LINKS=DIR to install from a directory of wheels offline);
#   3. /etc/agentd/: from deploy/fleet-lab/ the files of this machine, and certs/ with
#      only this machine's certificates (root:agentd, keys 0640) from
#      deploy/fleet-lab/certs, which `agentd certs` must have made first (README.md there);
#   4. the unit files into /etc/systemd/system/, `systemctl daemon-reload`;
#   5. router: `systemctl enable` the router and the recorder (started at the next boot, or
#      now with `systemctl start agentd-router agentd-record`). agent: nothing is enabled,
#      since starting agentd@ID arms the drone: `systemctl start agentd@ID` by hand.
#
# FLEET_DIR=path/to/another/layout uses another folder laid out like deploy/fleet-lab.
set -eu

usage() {
    echo "usage: $0 router | agent ID" >&2
    exit 2
}

[ $# -ge 1 ] || usage
ROLE=$1
ID=${2:-}
case "$ROLE" in
    router) [ -z "$ID" ] || usage ;;
    agent) [ -n "$ID" ] || usage ;;
    *) usage ;;
esac
[ "$(id -u)" -eq 0 ] || { echo "$0: run as root" >&2; exit 1; }

HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
FLEET_DIR=${FLEET_DIR:-$REPO/deploy/fleet-lab}
CERTS=$FLEET_DIR/certs
MISSION=$FLEET_DIR/formation-4-post-lab.toml
PREFIX=/opt/agentd
ETC=/etc/agentd
UNITS=/etc/systemd/system

need() {
    for f in "$@"; do
        [ -f "$f" ] || { echo "$0: missing $f" >&2; exit 1; }
    done
}

if [ "$ROLE" = router ]; then
    need "$FLEET_DIR/router.env" "$CERTS/ca.pem" "$CERTS/router.pem" "$CERTS/router.key" \
        "$CERTS/fleet-certs.toml" "$CERTS/recorder.pem" "$CERTS/recorder.key" \
        "$HERE/agentd-router.service" "$HERE/agentd-record.service"
else
    need "$FLEET_DIR/$ID.toml" "$MISSION" "$CERTS/ca.pem" "$CERTS/$ID.pem" "$CERTS/$ID.key" \
        "$HERE/agentd@.service"
fi

# 1. the user
if ! id agentd >/dev/null 2>&1; then
    useradd --system --user-group --no-create-home --home-dir /var/lib/agentd --shell /usr/sbin/nologin agentd
fi

# 2. the program
if [ ! -x "$PREFIX/venv/bin/python" ]; then
    python3 -m venv "$PREFIX/venv"
fi
"$PREFIX/venv/bin/pip" install --quiet "$REPO"

# 3. the configuration and the certificates of this machine only
install -d -m 0750 -o root -g agentd "$ETC" "$ETC/certs"
if [ "$ROLE" = router ]; then
    install -m 0640 -o root -g agentd "$FLEET_DIR/router.env" "$ETC/router.env"
    install -m 0644 -o root -g agentd "$CERTS/ca.pem" "$CERTS/router.pem" "$CERTS/fleet-certs.toml" \
        "$CERTS/recorder.pem" "$ETC/certs/"
    install -m 0640 -o root -g agentd "$CERTS/router.key" "$CERTS/recorder.key" "$ETC/certs/"
else
    install -m 0640 -o root -g agentd "$FLEET_DIR/$ID.toml" "$MISSION" "$ETC/"
    install -m 0644 -o root -g agentd "$CERTS/ca.pem" "$CERTS/$ID.pem" "$ETC/certs/"
    install -m 0640 -o root -g agentd "$CERTS/$ID.key" "$ETC/certs/"
fi

# 4. the units
if [ "$ROLE" = router ]; then
    install -m 0644 "$HERE/agentd-router.service" "$HERE/agentd-record.service" "$UNITS/"
else
    install -m 0644 "$HERE/agentd@.service" "$UNITS/"
fi
systemctl daemon-reload

# 5. enable (router machine only)
if [ "$ROLE" = router ]; then
    systemctl enable agentd-router.service agentd-record.service
    echo "installed; start now with: systemctl start agentd-router agentd-record"
else
    # the files as the daemon will read them, without flying: exit 0 or one line naming the file and key
    runuser -u agentd -- "$PREFIX/venv/bin/agentd" run --config "$ETC/$ID.toml" --print-config >/dev/null
    echo "installed; fly with: systemctl start agentd@$ID (arms and takes off)"
fi
