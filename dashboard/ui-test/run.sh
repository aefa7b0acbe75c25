#!/usr/bin/env bash
# The dashboard's browser test: installs what it needs (Debian chromium, playwright-core from
# npm), starts `avery demo` with simulated drones on free ports, logs in with the operator the
# demo prints, drives the page headless.
# Usage: dashboard/ui-test/run.sh [path/to/avery]   (screenshots and report: $UI_OUT)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
export UI_OUT="${UI_OUT:-${CARGO_TARGET_DIR:-$HOME/.cache/avery-target}/ui-test}"
export SIM_UAVS="${SIM_UAVS:-50}"
if [ ! -x /usr/bin/chromium ]; then
  echo "installing Debian's chromium"
  if [ "$(id -u)" = 0 ]; then apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium
  else sudo apt-get update -q && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; fi
fi
(cd "$here" && { [ -d node_modules/playwright-core ] || npm install --no-audit --no-fund --silent; })
avery="${1:-}"
if [ -z "$avery" ]; then
  (cd "$root" && cargo build --quiet --bin avery)
  avery="${CARGO_TARGET_DIR:-$HOME/.cache/avery-target}/debug/avery"
fi
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
log="$UI_OUT/demo.log"
mkdir -p "$UI_OUT"
"$avery" demo --duration 240 --router-port 0 --http "127.0.0.1:$port" --sim-uavs "$SIM_UAVS" --sim-hz 1 > "$log" 2>&1 &
demo=$!
trap 'kill $demo 2>/dev/null || true; wait $demo 2>/dev/null || true' EXIT
# The demo prints `dashboard: URL` and `login: USER PASSWORD` (a generated operator).
for _ in $(seq 1 120); do grep -q '^dashboard: ' "$log" && grep -q '^login: ' "$log" && break; sleep 0.5; done
grep -q '^dashboard: ' "$log" || { cat "$log"; echo "the demo did not start"; exit 1; }
read -r _ user password _ < <(grep -m1 '^login: ' "$log") || true
[ -n "${user:-}" ] && [ -n "${password:-}" ] || { cat "$log"; echo "the demo printed no 'login: USER PASSWORD' line"; exit 1; }
# Through the environment, not argv: the password stays out of `ps`.
(cd "$here" && AVERY_USER="$user" AVERY_PASSWORD="$password" node ui.test.mjs "http://127.0.0.1:$port/")
