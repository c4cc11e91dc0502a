#!/usr/bin/env bash
# Several replicas on one machine, to try the multi-replica setup (the same as
# deploy/k8s/colabsfm-replicas.yaml, without Kubernetes):
#   deploy/replicas.sh [N] [DATABASE_URL]
# Starts N (3) release `colabsfm serve` processes on 127.0.0.1:50051, :50052, … against one
# PostgreSQL database (DATABASE_URL, default: database `colabsfm` on the server
# scripts/postgres-for-tests.sh finds or starts, created when missing), each with its own
# scratch folder under ./colabsfm-replicas/ and its log in ./colabsfm-replicas/N.log. Prints an
# API key of tenant `demo` (created on first use) and runs until Ctrl-C, which stops them all.
set -euo pipefail
N=${1:-3}
cd "$(dirname "$0")/.."
if [ -n "${2:-}" ]; then
  URL=$2
else
  PG=$(bash scripts/postgres-for-tests.sh)
  export PGOPTIONS="-c client_min_messages=warning"
  psql -X -q -At -d "$PG/postgres" -c "SELECT 1 FROM pg_database WHERE datname = 'colabsfm'" |
    grep -q 1 || psql -X -q -d "$PG/postgres" -c "CREATE DATABASE colabsfm"
  URL="$PG/colabsfm"
fi
bash scripts/fetch-onnxruntime.sh >/dev/null
cargo build --release -p colabsfm --bin colabsfm
BIN=target/release/colabsfm
echo "key for tenant demo: $("$BIN" admin --database-url "$URL" create-key demo --create-tenant 2>/dev/null)"
mkdir -p colabsfm-replicas
PIDS=()
trap 'kill -TERM "${PIDS[@]}" 2>/dev/null; wait' INT TERM EXIT
for i in $(seq "$N"); do
  port=$((50050 + i))
  "$BIN" serve --database-url "$URL" --data-dir "colabsfm-replicas/$i" \
    --listen "127.0.0.1:$port" 2>"colabsfm-replicas/$i.log" &
  PIDS+=($!)
  echo "replica $i: http://127.0.0.1:$port (log colabsfm-replicas/$i.log)"
done
wait
