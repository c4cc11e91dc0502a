#!/usr/bin/env bash
# Load benchmark of `colabsfm serve` on loopback (not a CI test).
#   deploy/loadbench.sh [CLIENTS] [SECONDS] [WORKERS]      (PROFILE=debug for a debug build)
# Builds release, starts a server on 127.0.0.1 with a fresh data dir, runs CLIENTS concurrent
# synchronous-registration loops for SECONDS, prints registrations/s, p50/p99 latency, errors
# and the server's peak resident memory (VmHWM), then stops the server.
set -euo pipefail
CLIENTS=${1:-4}
SECONDS_=${2:-20}
WORKERS=${3:-2}
cd "$(dirname "$0")/.."
PROFILE=${PROFILE:-release}
if [ "$PROFILE" = release ]; then
  cargo build --release -p colabsfm --bin colabsfm --example loadbench
else
  cargo build -p colabsfm --bin colabsfm --example loadbench
  PROFILE=debug
fi
BIN=target/$PROFILE/colabsfm
DATA=$(mktemp -d)
trap 'kill "$PID" 2>/dev/null || true; rm -rf "$DATA"' EXIT
KEY=$("$BIN" admin --data-dir "$DATA" create-key bench --create-tenant)
"$BIN" serve --data-dir "$DATA" --listen 127.0.0.1:0 --workers "$WORKERS" \
  --set jobs.queue_capacity=1024 --set registration.prepare_max_points=5000 >"$DATA/out" 2>"$DATA/err" &
PID=$!
for _ in $(seq 100); do grep -q "listening on" "$DATA/out" 2>/dev/null && break; sleep 0.1; done
ADDR=$(sed -n 's/^colabsfm listening on //p' "$DATA/out")
[ -n "$ADDR" ] || { cat "$DATA/err"; exit 1; }
echo "server $ADDR pid $PID workers $WORKERS"
"target/$PROFILE/examples/loadbench" --addr "$ADDR" --key "$KEY" --clients "$CLIENTS" --seconds "$SECONDS_"
echo "server_peak_rss_kib=$(awk '/VmHWM/ {print $2}' /proc/$PID/status)"
kill -TERM "$PID"; wait "$PID" || true
