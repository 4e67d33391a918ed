#!/usr/bin/env bash
# Install (or update) marabunta on one robot's single-board computer, as the systemd service
# marabunta@ID.  Idempotent: run it again with a new wheel or config to update the robot;
# run again with nothing changed, it leaves the running service alone (no restart).  It
# never restarts a robot in the middle of a run: before its first change it reads the
# service's status.json and refuses (exit 75, nothing changed) while a run is scheduled
# or running, or with --wait-run S waits up to S seconds for the run to end.
#
#   sudo deploy/install-robot.sh --id 3 --config robot-3.yaml --key swarm.key \
#       --wheel marabunta-0.1.0-py3-none-any.whl [--wheelhouse DIR] [--chrony-server LAPTOP] \
#       [--rfcomm 00:11:22:33:44:55[,CHANNEL[,DEVICE]]]
#
# Lays out:
#   /opt/marabunta/venv                 the wheel and deploy/requirements-robot.txt in a venv
#                                       (no lab extra: no matplotlib, no networkx; scipy and
#                                       filterpy only for a config naming that localiser)
#   /etc/marabunta/ID.yaml              this robot's config (0644: no secret; fleet status
#                                       reads it as the ssh user)
#   /etc/marabunta/<swarm.key_file>     the swarm key (0600 marabunta:marabunta)
#   /etc/marabunta/ID.rfcomm            the eBot's Bluetooth address (with --rfcomm)
#   /var/log/marabunta/ID               run logs (the unit's LogsDirectory, default log.dir)
#   /etc/sysusers.d/marabunta.conf      the service user
#   /etc/systemd/system/marabunta@.service, marabunta-rfcomm@.service,
#       marabunta-time-wait.service (a bounded wait for chrony), and a drop-in
#       marabunta@ID.service.d/50-devices.conf ordering the unit after the config's devices
#   /etc/udev/rules.d/99-marabunta.rules     /dev/xbee, rfcomm permissions
#   /etc/chrony/conf.d/marabunta.conf   chrony pointed at the lab laptop (--chrony-server)
# then checks the config AS the service user, with the log folder the unit grants, and
# (re)starts the service if anything changed, failing loudly if it does not come up.
#
# Options:
#   --wheel FILE | --source DIR   what to install (default: this checkout)
#   --wheelhouse DIR              install offline from these wheels (pip --no-index)
#   --python PY                   interpreter of the venv (default /usr/bin/python3: a
#                                 service must not use an interpreter under /root or /home)
#   --system-site-packages        let the venv see the system's packages (e.g. apt numpy)
#   --root DIR                    stage everything under DIR (no apt, no systemctl): for
#                                 inspection and tests; the user is created in DIR/etc
#   --no-packages                 skip apt-get (bluez, chrony, python3-venv)
#   --no-start                    install and check, but do not (re)start the service
#   --wait-run S                  a run in progress: wait up to S s for it to end (default
#                                 0: refuse at once, exit 75, nothing changed)
set -euo pipefail

here=$(cd "$(dirname "$0")/.." && pwd)
root=""
id=""
config=""
key=""
wheel=""
source_dir=""
wheelhouse=""
python=/usr/bin/python3
venv_args=()
packages=1
start=1
chrony_server=""
rfcomm=""
wait_run=0
user=marabunta

die() { echo "install-robot: error: $*" >&2; exit 2; }
step() { echo "install-robot: [$id] $*"; }

while (($#)); do
    case "$1" in
        --id) id=${2:?}; shift 2 ;;
        --config) config=${2:?}; shift 2 ;;
        --key) key=${2:?}; shift 2 ;;
        --wheel) wheel=${2:?}; shift 2 ;;
        --source) source_dir=${2:?}; shift 2 ;;
        --wheelhouse) wheelhouse=${2:?}; shift 2 ;;
        --python) python=${2:?}; shift 2 ;;
        --system-site-packages) venv_args+=(--system-site-packages); shift ;;
        --root) root=${2:?}; shift 2 ;;
        --no-packages) packages=0; shift ;;
        --no-start) start=0; shift ;;
        --chrony-server) chrony_server=${2:?}; shift 2 ;;
        --rfcomm) rfcomm=${2:?}; shift 2 ;;
        --wait-run) wait_run=${2:?}; shift 2 ;;
        -h|--help) sed -n '2,45p' "$0"; exit 0 ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
done
[[ "$id" =~ ^[0-9]+$ ]] || die "--id ROBOT_ID is required (an integer, the unit's instance)"
[[ -n "$config" && -f "$config" ]] || die "--config FILE is required and must exist"
[[ -n "$key" && -f "$key" ]] || die "--key FILE is required and must exist"
[[ -z "$wheel" || -f "$wheel" ]] || die "--wheel $wheel: no such file"
[[ -z "$wheelhouse" || -d "$wheelhouse" ]] || die "--wheelhouse $wheelhouse: no such folder"
[[ "$wait_run" =~ ^[0-9]+$ ]] || die "--wait-run $wait_run: expected whole seconds"
[[ -x "$python" ]] || die "--python $python: not an executable interpreter"
[[ -z "$chrony_server" || "$chrony_server" =~ ^[A-Za-z0-9.:_-]+$ ]] ||
    die "--chrony-server $chrony_server: not a host name or address"
if [[ -n "$rfcomm" ]]; then
    IFS=, read -r bt_addr bt_channel bt_dev <<<"$rfcomm"
    [[ "$bt_addr" =~ ^([0-9A-Fa-f]{2}:){5}[0-9A-Fa-f]{2}$ ]] ||
        die "--rfcomm $rfcomm: expected a Bluetooth address like 00:11:22:33:44:55[,CHANNEL[,DEV]]"
    bt_channel=${bt_channel:-1}
    bt_dev=${bt_dev:-0}
fi
if [[ -z "$root" ]]; then
    ((EUID == 0)) || die "run as root (sudo), or stage with --root DIR"
else
    mkdir -p "$root"
    root=$(cd "$root" && pwd)
fi
am_root=0
((EUID == 0)) && am_root=1

opt="$root/opt/marabunta"
etc="$root/etc/marabunta"
logs="$root/var/log/marabunta/$id"
unitdir="$root/etc/systemd/system"
changed=()

unit="marabunta@$id.service"
guarded=0

live() {  # a service of this robot is running on this machine (not staging)
    [[ -z "$root" ]] && systemctl is-active --quiet "$unit" 2>/dev/null
}

run_state() {  # "STATE RUN" from the service's status.json (nothing when unreadable)
    "$python" - "$logs/status.json" <<'EOF' 2>/dev/null || true
import json, sys
try:
    st = json.load(open(sys.argv[1], encoding="utf-8"))
    print(st.get("state", ""), st.get("run_id") or "-")
except (OSError, ValueError):
    pass
EOF
}

# called before the first change: a robot in a run is never changed (nor restarted) under it
guard_run() {
    ((guarded)) && return 0
    guarded=1
    live || return 0
    local state run waited=0
    while read -r state run <<<"$(run_state)" && [[ "$state" == running || "$state" == scheduled ]]; do
        if ((waited >= wait_run)); then
            echo "install-robot: error: robot $id is $state (run $run, $logs/status.json):" \
                "nothing was changed; install again after the run ends, or with --wait-run" \
                "SECONDS to wait for it" >&2
            exit 75
        fi
        ((waited > 0)) || step "run $run is $state: waiting up to $wait_run s for it to end"
        sleep 2
        waited=$((waited + 2))
    done
}

# put FILE at DEST with MODE [OWNER:GROUP [doc]] only if its content or mode differ; a
# "doc" file (the README) is no change the service needs a restart for
put() {
    local src=$1 dest=$2 mode=$3 owner=${4:-} kind=${5:-}
    mkdir -p "$(dirname "$dest")"
    if [[ -f "$dest" ]] && cmp -s "$src" "$dest" &&
        [[ "$(stat -c %a "$dest")" == "${mode#0}" ]]; then
        [[ -z "$owner" || $am_root == 0 ]] || chown "$owner" "$dest"
        return 0
    fi
    [[ "$kind" == doc ]] || guard_run
    local tmp
    tmp=$(mktemp "$dest.XXXXXX")
    cat "$src" >"$tmp"
    chmod "$mode" "$tmp"
    [[ -z "$owner" || $am_root == 0 ]] || chown "$owner" "$tmp"
    mv -f "$tmp" "$dest"
    [[ "$kind" == doc ]] || changed+=("${dest#"$root"}")
}

put_text() {  # put_text DEST MODE <<<content
    local tmp
    tmp=$(mktemp)
    cat >"$tmp"
    put "$tmp" "$1" "$2"
    rm -f "$tmp"
}

# several robots of one computer (tests, a bench) installed at once share the venv: one at a time
mkdir -p "$opt"
exec 9>"$opt/.install.lock"
flock 9

# -- 1. system packages -----------------------------------------------------------------------
if ((packages)) && [[ -z "$root" ]] && command -v apt-get >/dev/null; then
    need=()
    for p in bluez chrony python3-venv; do
        dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
    done
    if ((${#need[@]})); then
        step "installing system packages: ${need[*]}"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
    fi
fi

# -- 2. the service user ------------------------------------------------------------------------
step "service user '$user'"
put "$here/systemd/sysusers.d/marabunta.conf" "$root/etc/sysusers.d/marabunta.conf" 0644
if [[ -n "$root" ]]; then
    # the staged user database starts as a copy of this machine's, so the staged user gets
    # an id that is free here too and the system groups (dialout) keep their ids
    mkdir -p "$root/etc"
    for f in passwd group; do
        [[ -f "$root/etc/$f" ]] || cp "/etc/$f" "$root/etc/$f"
    done
    systemd-sysusers --root="$root" "$root/etc/sysusers.d/marabunta.conf"
elif command -v systemd-sysusers >/dev/null; then
    systemd-sysusers /etc/sysusers.d/marabunta.conf
elif ! id -u "$user" >/dev/null 2>&1; then
    useradd --system --home-dir /var/lib/marabunta --no-create-home \
        --shell /usr/sbin/nologin "$user"
fi
uid=$(awk -F: -v u="$user" '$1 == u {print $3}' "$root/etc/passwd")
gid=$(awk -F: -v u="$user" '$1 == u {print $4}' "$root/etc/passwd")
dialout=$(awk -F: '$1 == "dialout" {print $3}' "$root/etc/group")
[[ -n "$uid" && -n "$gid" ]] || die "user $user was not created in $root/etc/passwd"
owner="$uid:$gid"

# -- 3. the venv, the config's needs, the wheel ----------------------------------------------------
venv="$opt/venv"
if [[ ! -x "$venv/bin/python" ]]; then
    guard_run
    step "creating $venv"
    mkdir -p "$opt"
    "$python" -m venv "${venv_args[@]}" "$venv"
    changed+=("/opt/marabunta/venv")
fi
index=()
[[ -z "$wheelhouse" ]] || index=(--no-index --find-links "$wheelhouse")
pip=("$venv/bin/python" -m pip --disable-pip-version-check --quiet install "${index[@]}")
requirements="$here/deploy/requirements-robot.txt"
if ! "$venv/bin/python" -c 'import yaml' 2>/dev/null; then
    guard_run
    step "installing the robot's dependencies ($(basename "$requirements"))"
    "${pip[@]}" -r "$requirements"
fi
# what the config needs: its robot id, its key's place, and its eBot localiser engine
# (filterpy's engine alone needs scipy and filterpy: most of a robot install's size)
cfg_info=$("$venv/bin/python" - "$config" <<'EOF'
import sys, yaml
try:
    data = yaml.safe_load(open(sys.argv[1], encoding="utf-8")) or {}
except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
    print("", "swarm.key", "-", str(err).replace("\n", " "))
    sys.exit(0)
def section(d, name):
    v = d.get(name) if isinstance(d, dict) else None
    return v if isinstance(v, dict) else {}
robot, swarm, body = section(data, "robot"), section(data, "swarm"), section(data, "body")
engine = section(section(body, "settings"), "localiser").get("engine", "")
fp = "filterpy" if body.get("backend") == "ebot" and engine == "filterpy" else "-"
print(robot.get("id", ""), swarm.get("key_file", "swarm.key"), fp)
EOF
)
read -r file_id key_file needs cfg_error <<<"$cfg_info"
[[ -z "${cfg_error:-}" ]] || die "$config: not a readable YAML config: $cfg_error"
[[ "$file_id" == "$id" ]] ||
    die "$config: robot.id: is ${file_id:-missing}, but this is robot --id $id"
if [[ -z "$wheel" ]]; then
    src=${source_dir:-$here}
    build=$(mktemp -d)
    trap 'rm -rf "$build"' EXIT
    step "building a wheel from $src"
    "$venv/bin/python" -m pip wheel --quiet --no-deps --disable-pip-version-check "${index[@]}" \
        -w "$build" "$src"
    wheel=$(ls "$build"/marabunta-*.whl)
fi
# the wheel's content (its RECORD: every file's hash), not the zip's bytes: two builds of
# one checkout differ in their timestamps only, and must not count as an update
wheel_id=$("$venv/bin/python" - "$wheel" <<'EOF'
import hashlib, sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z:
    record = [n for n in z.namelist() if n.endswith(".dist-info/RECORD")]
    print(hashlib.sha256(z.read(record[0]) if record else open(sys.argv[1], "rb").read()).hexdigest())
EOF
)
want="$wheel_id $(sha256sum "$requirements" | cut -d' ' -f1) $needs"
have=$(cat "$opt/install.id" 2>/dev/null || true)
if [[ "$want" != "$have" ]]; then
    guard_run
    step "installing $(basename "$wheel") and its robot dependencies"
    # the robot's dependencies only (deploy/requirements-robot.txt), and the wheel itself
    # without resolving its dependencies
    "${pip[@]}" -r "$requirements"
    if [[ "$needs" == filterpy ]]; then
        step "localiser engine filterpy: installing scipy and filterpy"
        # filterpy without the matplotlib it declares but never imports
        "${pip[@]}" "scipy>=1.10"
        "${pip[@]}" --no-deps "filterpy>=1.4"
    elif "$venv/bin/python" -m pip --disable-pip-version-check show -q filterpy scipy \
        >/dev/null 2>&1; then
        step "no filterpy localiser in the config: removing scipy and filterpy"
        "$venv/bin/python" -m pip --disable-pip-version-check --quiet uninstall -y filterpy scipy
    fi
    "${pip[@]}" --force-reinstall --no-deps "$wheel"
    echo "$want" >"$opt/install.id"
    rm -f "$opt/wheel.sha256"  # the previous installers' record
    changed+=("/opt/marabunta/venv ($(basename "$wheel"))")
else
    step "$(basename "$wheel") already installed"
fi
put "$here/README.md" "$opt/README.md" 0644 "" doc
exe="$venv/bin/marabunta"

# -- 4. config and key -------------------------------------------------------------------------------
step "config /etc/marabunta/$id.yaml"
mkdir -p "$etc"
chmod 0755 "$etc"
case "$key_file" in
    /etc/marabunta/*) [[ -z "$root" ]] || die "$config: swarm.key_file: use a path relative to" \
        "the config (e.g. swarm.key) to stage with --root" ; key_dest="$root$key_file" ;;
    /*) die "$config: swarm.key_file: must be in /etc/marabunta (relative: swarm.key), got $key_file" ;;
    *) key_dest="$etc/$key_file" ;;
esac
put "$config" "$etc/$id.yaml" 0644 "0:0"
# 0600, owned by the service user: the runtime refuses a key its group or others can read
put "$key" "$key_dest" 0600 "$owner"
if [[ -n "$rfcomm" ]]; then
    put_text "$etc/$id.rfcomm" 0644 <<EOF
# robot $id's eBot, bound by marabunta-rfcomm@$id.service (deploy/install-robot.sh --rfcomm)
EBOT_ADDRESS=$bt_addr
RFCOMM_CHANNEL=$bt_channel
RFCOMM_DEVICE=$bt_dev
EOF
fi

# -- 5. the log folder the unit grants (LogsDirectory=marabunta/%i) ---------------------------------------
mkdir -p "$root/var/log/marabunta" "$logs"
chmod 0755 "$root/var/log/marabunta" "$logs"
((am_root == 0)) || chown "$owner" "$logs"

# -- 6. check, as the service user, with exactly the unit's writable folder --------------------------------
# differs SRC DEST: DEST is missing or not SRC (what put would write)
differs() { [[ ! -f "$2" ]] || ! cmp -s "$1" "$2"; }
units=(marabunta@.service marabunta-rfcomm@.service marabunta-time-wait.service)
pending=("${changed[@]}")
for u in "${units[@]}"; do
    differs "$here/systemd/$u" "$unitdir/$u" && pending+=("$u")
done
differs "$here/systemd/udev/99-marabunta.rules" "$root/etc/udev/rules.d/99-marabunta.rules" &&
    pending+=(99-marabunta.rules)
if ((${#pending[@]} == 0)) && live; then
    # nothing to update: the running service is left alone, and is the proof that its
    # config works (the check would open the radio or the eBot port it holds)
    step "nothing to update: marabunta@$id keeps running"
else
    guard_run
    # the check opens the bus and the body as the service does: a running service holding
    # the radio or the eBot's port would make it fail, so an update stops it first
    if live; then
        step "stopping marabunta@$id for the update"
        systemctl stop "$unit"
    fi
    step "checking the config as user $user (uid $uid)"
    as_user=()
    if ((am_root)); then
        groups=$gid${dialout:+,$dialout}
        as_user=(setpriv --reuid="$uid" --regid="$gid" --groups="$groups" --inh-caps=-all
            --no-new-privs)
    fi
    rc=0
    out=$("${as_user[@]}" env -i PATH=/usr/bin:/bin LOGS_DIRECTORY="$logs" \
        "$exe" check --json --config "$etc/$id.yaml" 2>/dev/null) || rc=$?
    json_field() {
        echo "$out" | "$venv/bin/python" -c "import json,sys
v = json.loads(sys.stdin.read().strip().splitlines()[-1]).get(sys.argv[1], '')
print(' '.join(v) if isinstance(v, list) else v)" "$1"
    }
    if ((rc == 75)) && [[ "$out" == *not_there_yet* ]]; then
        # a device (the eBot's link, the XBee, the LAN address) is not there yet: the
        # config is good, and the service waits for the device, saying so in its status
        step "not there yet: $(json_field not_there_yet)"
        step "the service will wait for it"
    elif ((rc != 0)); then
        "${as_user[@]}" env -i PATH=/usr/bin:/bin LOGS_DIRECTORY="$logs" \
            "$exe" check --config "$etc/$id.yaml" >&2 || true
        die "robot $id's config does not work as user $user; the service was not (re)started"
    fi
    log_dir=$(json_field log_dir)
    case "$log_dir/" in
        "$logs"/*) ;;
        *) die "$etc/$id.yaml: log.dir: the service may only write in /var/log/marabunta/$id" \
            "(leave log.dir unset for that default), got $log_dir" ;;
    esac
    devices=$(json_field devices)
fi

# -- 7. units, drop-in, udev, chrony ----------------------------------------------------------------------
step "systemd units and udev rules"
for u in "${units[@]}"; do
    put "$here/systemd/$u" "$unitdir/$u" 0644
done
put "$here/systemd/udev/99-marabunta.rules" "$root/etc/udev/rules.d/99-marabunta.rules" 0644
units_changed=("${changed[@]}")
if [[ -n "${devices+set}" ]]; then
    dev_units=()
    for d in $devices; do
        if command -v systemd-escape >/dev/null; then
            dev_units+=("$(systemd-escape --path --suffix=device "$d")")
        else
            dev_units+=("$(echo "${d#/}" | sed 's/-/\\x2d/g; s#/#-#g').device")
        fi
    done
    dropin=$(mktemp)
    {
        echo "# written by deploy/install-robot.sh: the devices robot $id's config names."
        echo "# Ordering only: a device that is not there yet does not hold the start (the"
        echo "# service waits for it itself, saying so in its status)."
        echo "[Unit]"
        if ((${#dev_units[@]})); then
            echo "After=${dev_units[*]}"
        fi
    } >"$dropin"
    put "$dropin" "$unitdir/marabunta@$id.service.d/50-devices.conf" 0644
    rm -f "$dropin"
fi
chrony_changed=0
if [[ -n "$chrony_server" ]]; then
    n=${#changed[@]}
    put_text "$root/etc/chrony/conf.d/marabunta.conf" 0644 <<EOF
# written by deploy/install-robot.sh: follow the lab laptop's clock closely
server $chrony_server iburst minpoll 2 maxpoll 4 prefer
# a board without an RTC boots far off: step the clock during the first updates
makestep 1 3
EOF
    ((${#changed[@]} == n)) || chrony_changed=1
fi

# -- 8. (re)start, only if something changed -----------------------------------------------------------
if [[ -z "$root" ]] && ((start)); then
    if ((${#units_changed[@]})); then
        systemctl daemon-reload
        if command -v udevadm >/dev/null; then
            udevadm control --reload || true
            udevadm trigger --subsystem-match=tty || true
        fi
    fi
    if ((chrony_changed)); then
        # chrony only: marabunta-time-wait (a oneshot that stays active) is not re-armed
        systemctl restart chrony.service || systemctl restart chronyd.service || true
    fi
    systemctl is-enabled --quiet "$unit" 2>/dev/null || systemctl enable --quiet "$unit"
    if [[ -n "$rfcomm" ]]; then
        systemctl is-enabled --quiet "marabunta-rfcomm@$id.service" 2>/dev/null ||
            systemctl enable --quiet "marabunta-rfcomm@$id.service"
        if ((${#changed[@]})) || ! systemctl is-active --quiet "marabunta-rfcomm@$id.service"; then
            systemctl restart "marabunta-rfcomm@$id.service"
        fi
    fi
    if ((${#changed[@]})) || ! live; then
        step "(re)starting marabunta@$id"
        # Type=notify: restart returns once the runtime sent READY=1 (comms and body up, or
        # waiting for a device that is not there yet: its status says which)
        if ! systemctl restart "$unit" || ! systemctl is-active --quiet "$unit"; then
            journalctl -u "$unit" -n 20 --no-pager >&2 || true
            echo "install-robot: error: marabunta@$id did not start" >&2
            exit 1
        fi
    fi
    step "marabunta@$id is running: $(systemctl show -p StatusText --value "$unit")"
fi
if ((${#changed[@]})); then
    step "changed: ${changed[*]}"
else
    step "nothing changed"
fi
echo "install-robot: ok: robot $id installed in ${root:-/}"
