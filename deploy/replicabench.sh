#!/usr/bin/env bash
# Replica benchmark (not a CI test): 1, 2 and 3 `colabsfm serve` replicas on loopback against one
# PostgreSQL database, each with WORKERS workers and one ONNX Runtime thread per worker.
#   deploy/replicabench.sh [CLIENTS] [SECONDS] [UPLOADS] [WORKERS]   (PROFILE=debug for a debug build)
# For each replica count: a fresh database, the loadbench client (server/examples/loadbench.rs)
# with CLIENTS clients spread over the replicas, UPLOADS map uploads, then synchronous
# `POST /register` loops for SECONDS (jobs queued on one replica are run by any replica's
# workers). Prints one table row per replica count. PostgreSQL: $COLABSFM_BENCH_POSTGRES
# (server URL without a database), else what scripts/postgres-for-tests.sh finds or starts.
set -euo pipefail
CLIENTS=${1:-6}
SECONDS_=${2:-20}
UPLOADS=${3:-48}
WORKERS=${4:-1}
cd "$(dirname "$0")/.."
PROFILE=${PROFILE:-release}
if [ "$PROFILE" = release ]; then
  cargo build --release -p colabsfm --bin colabsfm --example loadbench
else
  cargo build -p colabsfm --bin colabsfm --example loadbench
  PROFILE=debug
fi
BIN=target/$PROFILE/colabsfm
export PGOPTIONS="-c client_min_messages=warning"
PG=${COLABSFM_BENCH_POSTGRES:-$(bash scripts/postgres-for-tests.sh)}
WORK=$(mktemp -d)
PIDS=()
stop() { for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; PIDS=(); }
trap 'stop; rm -rf "$WORK"' EXIT
printf '| replicas | uploads/s | upload p50 / p99 ms | registrations/s | register p50 / p99 ms | errors |\n'
printf '|---:|---:|---:|---:|---:|---:|\n'
for R in 1 2 3; do
  DB="colabsfm_bench_${R}_$$"
  psql -X -q -d "$PG/postgres" -c "DROP DATABASE IF EXISTS $DB" -c "CREATE DATABASE $DB"
  URL="$PG/$DB"
  KEY=$("$BIN" admin --database-url "$URL" create-key bench --create-tenant 2>/dev/null)
  ADDRS=()
  for i in $(seq "$R"); do
    mkdir -p "$WORK/$R-$i"
    "$BIN" serve --database-url "$URL" --data-dir "$WORK/$R-$i" --listen 127.0.0.1:0 \
      --workers "$WORKERS" --set network.threads=1 --set jobs.queue_capacity=1024 \
      --set registration.prepare_max_points=5000 >"$WORK/$R-$i/out" 2>"$WORK/$R-$i/err" &
    PIDS+=($!)
    for _ in $(seq 300); do grep -q "listening on" "$WORK/$R-$i/out" 2>/dev/null && break; sleep 0.1; done
    ADDR=$(sed -n 's/^colabsfm listening on //p' "$WORK/$R-$i/out")
    [ -n "$ADDR" ] || { cat "$WORK/$R-$i/err" >&2; exit 1; }
    ADDRS+=("$ADDR")
  done
  OUT=$("target/$PROFILE/examples/loadbench" --addr "$(IFS=,; echo "${ADDRS[*]}")" --key "$KEY" \
    --clients "$CLIENTS" --seconds "$SECONDS_" --uploads "$UPLOADS")
  echo "$OUT" >"$WORK/bench-$R.txt"
  get() { echo "$OUT" | tr ' ' '\n' | sed -n "s/^$1=//p"; }
  printf '| %d | %s | %s / %s | %s | %s / %s | %s |\n' "$R" "$(get uploads_per_second)" \
    "$(get upload_p50_ms)" "$(get upload_p99_ms)" "$(get per_second)" "$(get p50_ms)" \
    "$(get p99_ms)" "$(( $(get errors) + $(get upload_errors) ))"
  stop
  psql -X -q -d "$PG/postgres" -c "DROP DATABASE IF EXISTS $DB"
done
echo "($CLIENTS clients, ${SECONDS_} s of registrations, $UPLOADS uploads, $WORKERS worker(s) per replica, $(nproc) cores, $PROFILE build)"
