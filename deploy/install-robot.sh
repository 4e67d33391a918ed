#!/usr/bin/env bash
# Install marabunta on one robot's single-board computer, as a systemd service.
#
#   sudo deploy/install-robot.sh --config robot3.yaml --key swarm.key [--source DIR_OR_WHEEL]
#
# Lays out:
#   /opt/marabunta/venv            the package and its dependencies
#   /etc/marabunta/robot.yaml      this robot's config (validated before anything is enabled)
#   /etc/marabunta/swarm.key       the swarm key (0600 marabunta:marabunta: marabunta refuses
#                                  a key its group or others can read, as OpenSSH does)
#   /var/lib/marabunta/logs        run logs (the config's log.dir should point here)
#   /etc/systemd/system/marabunta.service
# then enables and starts the service.  --root DIR stages everything under DIR
# instead (for inspection and tests); --no-systemd skips users and systemctl.
set -euo pipefail

here=$(cd "$(dirname "$0")/.." && pwd)
root=""
config=""
key=""
source="$here"
systemd=1
venv_args=()

die() { echo "install-robot: $*" >&2; exit 2; }

while (($#)); do
    case "$1" in
        --config) config=${2:?}; shift 2 ;;
        --key) key=${2:?}; shift 2 ;;
        --source) source=${2:?}; shift 2 ;;
        --root) root=${2:?}; shift 2 ;;
        --no-systemd) systemd=0; shift ;;
        --system-site-packages) venv_args+=(--system-site-packages); shift ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
done
[[ -n "$config" && -f "$config" ]] || die "--config FILE is required and must exist"
[[ -n "$key" && -f "$key" ]] || die "--key FILE is required and must exist"

opt="$root/opt/marabunta"
etc="$root/etc/marabunta"
var="$root/var/lib/marabunta"
unitdir="$root/etc/systemd/system"

mkdir -p "$opt" "$etc" "$var/logs" "$unitdir"
if [[ ! -x "$opt/venv/bin/python" ]]; then
    python3 -m venv "${venv_args[@]}" "$opt/venv"
fi
"$opt/venv/bin/python" -m pip install --quiet --disable-pip-version-check "$source"
install -m 0644 "$here/README.md" "$opt/README.md"

install -m 0644 "$config" "$etc/robot.yaml"
install -m 0600 "$key" "$etc/swarm.key"
# refuse to enable a robot whose config or key is wrong (the message names file and key)
"$opt/venv/bin/marabunta" check --config "$etc/robot.yaml"
install -m 0644 "$here/systemd/marabunta.service" "$unitdir/marabunta.service"

if ((systemd)) && [[ -z "$root" ]]; then
    id -u marabunta >/dev/null 2>&1 || useradd --system --home /var/lib/marabunta \
        --shell /usr/sbin/nologin marabunta
    chown -R marabunta:marabunta "$var"
    chown marabunta:marabunta "$etc/swarm.key"
    systemctl daemon-reload
    systemctl enable --now marabunta.service
    systemctl --no-pager status marabunta.service | head -n 5
fi
echo "install-robot: installed marabunta in ${root:-/}"
