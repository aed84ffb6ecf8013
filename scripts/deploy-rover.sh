#!/usr/bin/env bash
# Deploys the rover agent to a rover's board from the operator's laptop:
#   1 build    the rover-agent .deb (scripts/build-debs.sh), unless --deb FILE
#   2 pair     ground-station pair: the rover's certificate and rover.toml (an existing CA and config are kept)
#   3 copy     the .deb and the rover's pairing files to the board
#   4 install  dpkg -i, and the config and keys into /etc/rover-agent (root:rover-agent, keys 0640)
#   5 check    the installed agent checks the installed config (--check-config)
#   6 restart  systemctl restart rover-agent
#   7 verify   the service is active, and the station's dashboard shows the rover connected
#
# usage: scripts/deploy-rover.sh (--target USER@HOST | --local-root DIR) --station-addr IP:PORT [options]
#   --target USER@HOST     the board, over ssh and scp (USER needs sudo)
#   --local-root DIR       deploy into DIR instead (a test of every step without another host:
#                          the package is unpacked into DIR, and step 6 starts DIR/usr/bin/rover-agent
#                          in the background, as the unit would, with --local-run-args)
#   --station-addr IP:PORT the station as the rover reaches it (the laptop's Wi-Fi address)
#   --rover-id ID          default rover-1
#   --pairing DIR          the station's pairing folder (default: pairing)
#   --deb FILE             install this package instead of building one
#   --ground-station BIN   default: ground-station on PATH, else target/release/ground-station
#   --dashboard URL        the station's dashboard (default http://127.0.0.1:8433)
#   --token-file FILE      the dashboard's token, when it has one
#   --wait-s N             how long step 7 waits for the rover (default 30)
#   --ssh-option OPT       passed to ssh and scp as -o OPT (repeatable)
#   --local-run-args ARGS  with --local-root: the agent's arguments after --config
#                          (default the unit's: --camera realsense --drive serial /dev/ttyACM0)
#   --dry-run              print every step's commands and run none
set -euo pipefail
# Paths given are relative to where it is run; the repository is the script's.
repo=$(cd "$(dirname "$0")/.." && pwd)

target="" root="" station_addr="" rover_id=rover-1 pairing=pairing deb="" gs="" dashboard=http://127.0.0.1:8433
token_file="" wait_s=30 dry=0 ssh_opts=() run_args="--camera realsense --drive serial /dev/ttyACM0"
die() { echo "deploy-rover.sh: $*" >&2; exit 2; }
while [ $# -gt 0 ]; do
  case "$1" in
    --target) target="$2"; shift 2 ;;
    --local-root) root="$2"; shift 2 ;;
    --station-addr) station_addr="$2"; shift 2 ;;
    --rover-id) rover_id="$2"; shift 2 ;;
    --pairing) pairing="$2"; shift 2 ;;
    --deb) deb="$2"; shift 2 ;;
    --ground-station) gs="$2"; shift 2 ;;
    --dashboard) dashboard="$2"; shift 2 ;;
    --token-file) token_file="$2"; shift 2 ;;
    --wait-s) wait_s="$2"; shift 2 ;;
    --ssh-option) ssh_opts+=(-o "$2"); shift 2 ;;
    --local-run-args) run_args="$2"; shift 2 ;;
    --dry-run) dry=1; shift ;;
    -h|--help) sed -n '2,29p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[ -n "$target" ] || [ -n "$root" ] || die "say where: --target USER@HOST or --local-root DIR"
[ -z "$target" ] || [ -z "$root" ] || die "--target and --local-root exclude each other"
[ -n "$station_addr" ] || die "--station-addr IP:PORT is required (the station as the rover reaches it)"
[[ "$station_addr" =~ ^[^:]+:[0-9]+$ ]] || die "--station-addr $station_addr: expected IP:PORT"
[[ "$rover_id" =~ ^[a-z0-9-]+$ ]] || die "--rover-id $rover_id: lowercase letters, digits and '-' only"
[[ "$wait_s" =~ ^[0-9]+$ ]] || die "--wait-s $wait_s: expected whole seconds"
[ -z "$deb" ] || [ "$dry" = 1 ] || [ -f "$deb" ] || die "--deb $deb: no such file"
[ -z "$token_file" ] || [ "$dry" = 1 ] || [ -r "$token_file" ] || die "--token-file $token_file: not readable"
if [ -z "$gs" ]; then
  gs=$(command -v ground-station || echo "$repo/target/release/ground-station")
fi
if [ -n "$root" ] && [ "$dry" = 0 ]; then
  mkdir -p "$root"
  root=$(cd "$root" && pwd)
fi

step() { echo "== $1"; }
# Runs a command here (or prints it under --dry-run).
here() {
  echo "+ $(printf '%q ' "$@")"
  [ "$dry" = 1 ] || "$@"
}
# Runs a shell command on the board (ssh), or here for --local-root.
on_board() {
  if [ -n "$target" ]; then
    echo "+ ssh ${ssh_opts[*]-} $target '$1'"
    [ "$dry" = 1 ] || ssh ${ssh_opts[@]+"${ssh_opts[@]}"} "$target" "$1"
  else
    here sh -c "$1"
  fi
}

rover_dir="$pairing/rovers/$rover_id"
# In the ssh user's home on the board (a private folder, not a guessable /tmp name).
stage=rover-deploy-$rover_id
etc=/etc/rover-agent
if [ -n "$root" ]; then
  stage="$root/tmp/rover-deploy"
  etc="$root/etc/rover-agent"
fi

step "1 build"
if [ -z "$deb" ]; then
  here bash "$repo/scripts/build-debs.sh"
  deb="$repo/target/debian/rover-agent_VERSION_amd64.deb"
  [ "$dry" = 1 ] || deb=$(ls -t "$repo"/target/debian/rover-agent_*.deb | head -1)
else
  echo "(using $deb)"
fi

step "2 pair"
here "$gs" pair --out "$pairing" --rover-id "$rover_id" --station-addr "$station_addr"

step "3 copy"
files=("$deb" "$rover_dir/rover.toml" "$rover_dir/rover.pem" "$rover_dir/rover.key" "$rover_dir/ca.pem")
if [ -n "$target" ]; then
  on_board "rm -rf $stage && mkdir -m 0700 $stage"
  here scp -q ${ssh_opts[@]+"${ssh_opts[@]}"} "${files[@]}" "$target:$stage/"
else
  here mkdir -p "$stage"
  here cp "${files[@]}" "$stage/"
fi
debname=$(basename "$deb")

step "4 install"
if [ -n "$target" ]; then
  on_board "sudo dpkg -i $stage/$debname && sudo install -o root -g rover-agent -m 0640 $stage/rover.toml $stage/rover.pem $stage/ca.pem $stage/rover.key $etc/ && rm -rf $stage"
else
  # No dpkg database in a local root: the package's files are unpacked as dpkg would place them.
  here dpkg-deb -x "$stage/$debname" "$root"
  here install -d -m 0750 "$etc"
  here install -m 0640 "$stage/rover.toml" "$stage/rover.pem" "$stage/ca.pem" "$stage/rover.key" "$etc/"
fi

step "5 check"
if [ -n "$target" ]; then
  on_board "sudo -u rover-agent /usr/bin/rover-agent run --config $etc/rover.toml $run_args --check-config"
else
  # shellcheck disable=SC2086
  here "$root/usr/bin/rover-agent" run --config "$etc/rover.toml" $run_args --check-config
fi

step "6 restart"
if [ -n "$target" ]; then
  on_board "sudo systemctl daemon-reload && sudo systemctl enable rover-agent && sudo systemctl restart rover-agent"
else
  pidfile="$root/run/rover-agent.pid"
  if [ "$dry" = 0 ] && [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
    here kill -TERM "$(cat "$pidfile")"
    for _ in $(seq 50); do kill -0 "$(cat "$pidfile")" 2>/dev/null || break; sleep 0.1; done
  fi
  here mkdir -p "$root/run" "$root/var/log"
  echo "+ $root/usr/bin/rover-agent run --config $etc/rover.toml $run_args >> $root/var/log/rover-agent.log 2>&1 &"
  if [ "$dry" = 0 ]; then
    # shellcheck disable=SC2086
    setsid "$root/usr/bin/rover-agent" run --config "$etc/rover.toml" $run_args >> "$root/var/log/rover-agent.log" 2>&1 < /dev/null &
    echo $! > "$pidfile"
  fi
fi

step "7 verify"
if [ -n "$target" ]; then
  on_board "systemctl is-active rover-agent"
else
  echo "+ kill -0 \$(cat $root/run/rover-agent.pid)"
  if [ "$dry" = 0 ]; then
    sleep 0.5
    kill -0 "$(cat "$pidfile")" 2>/dev/null || { echo "deploy-rover.sh: the agent exited; its log:" >&2; tail -20 "$root/var/log/rover-agent.log" >&2; exit 1; }
  fi
fi
echo "+ wait up to ${wait_s}s for $dashboard/api/snapshot to show $rover_id connected"
if [ "$dry" = 0 ]; then
  python3 - "$dashboard" "$rover_id" "$wait_s" "$token_file" <<'PY'
import json, sys, time, urllib.request
url, rover, wait_s, token_file = sys.argv[1].rstrip("/") + "/api/snapshot", sys.argv[2], int(sys.argv[3]), sys.argv[4]
headers = {}
if token_file:
    headers["Authorization"] = "Bearer " + open(token_file).read().strip()
deadline, last = time.monotonic() + wait_s, "no answer"
while True:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=2) as r:
            snap = json.load(r)
        mine = [x for x in snap.get("rovers", []) if x.get("id") == rover]
        if mine and mine[0].get("connected"):
            print(f"rover {rover} is connected to station {snap.get('station_id')}")
            sys.exit(0)
        last = "connected rovers: " + (", ".join(x["id"] for x in snap.get("rovers", []) if x.get("connected")) or "none")
    except Exception as e:  # the station may still be starting
        last = str(e)
    if time.monotonic() > deadline:
        sys.exit(f"deploy-rover.sh: rover {rover} did not reach the station within {wait_s}s ({url}: {last})")
    time.sleep(0.5)
PY
fi
if [ "$dry" = 1 ]; then echo "dry run: nothing was done"; else echo "deployed $rover_id"; fi
