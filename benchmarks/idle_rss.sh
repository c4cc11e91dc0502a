#!/usr/bin/env bash
# The server's resident set after a burst of large uploads, with and without returning freed
# heap memory to the system (`limits.memory_trim_s`), in one run on the same machine.
#
#   benchmarks/idle_rss.sh [MAPS] [POINTS]
#
# For each setting (trim off: `memory_trim_s = 0`; trim on: the default, 10 s) it starts a
# fresh `colabsfm serve` on loopback, uploads MAPS binary PLY clouds of POINTS random points
# each (defaults 6 and 1 000 000; four at a time over REST, automatic merging on, so the
# workers register them against each other), waits until no job is queued or running, then
# waits 25 s and prints VmRSS at start, the peak (VmHWM) and after the wait.
# Environment: PORT (default 50672), SET (extra `--set k=v` flags for both runs,
# space-separated, e.g. the caches off to see what they hold).
set -euo pipefail
cd "$(dirname "$0")/.."
MAPS=${1:-6}
POINTS=${2:-1000000}
PORT=${PORT:-50672}
cargo build --release -q --bin colabsfm
BIN=$PWD/target/release/colabsfm
WORK=$(mktemp -d)
trap 'kill "${PID:-}" 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$WORK"' EXIT

python3 - "$WORK" "$MAPS" "$POINTS" <<'PY'
import random, struct, sys
work, maps, points = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
for m in range(maps):
    rnd = random.Random(m)
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {points}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    # Points on the faces of a box of random proportions.
    sx, sy, sz = (rnd.uniform(1, 5) for _ in range(3))
    body = bytearray()
    pack = struct.Struct("<fff").pack
    for _ in range(points):
        u, v, face = rnd.random(), rnd.random(), rnd.randrange(6)
        p = [(u * sx, v * sy, 0.0), (u * sx, v * sy, sz), (0.0, u * sy, v * sz),
             (sx, u * sy, v * sz), (u * sx, 0.0, v * sz), (u * sx, sy, v * sz)][face]
        body += pack(*p)
    open(f"{work}/map{m}.ply", "wb").write(head + body)
PY

rss() { awk -v k="$2:" '$1 == k { printf "%.0f", $2 / 1024 }' "/proc/$1/status"; }
run() {
    local label=$1; shift
    local data="$WORK/data-$label"
    local key
    key=$("$BIN" admin --data-dir "$data" create-key rss --create-tenant)
    local extra=()
    for kv in ${SET:-}; do extra+=(--set "$kv"); done
    "$BIN" serve --data-dir "$data" --listen "127.0.0.1:$PORT" "$@" "${extra[@]}" > "$WORK/serve-$label.log" 2>&1 &
    PID=$!
    for _ in $(seq 100); do
        grep -q "listening on" "$WORK/serve-$label.log" && break
        sleep 0.1
    done
    local start
    start=$(rss "$PID" VmRSS)
    local url="http://127.0.0.1:$PORT"
    ls "$WORK"/map*.ply | xargs -P 4 -I{} curl -sf -o /dev/null -H "authorization: Bearer $key" \
        --data-binary @{} "$url/maps?format=ply"
    while true; do
        m=$(curl -sf "$url/metrics")
        q=$(awk '$1 == "colabsfm_jobs_queued" { print $2 }' <<< "$m")
        r=$(awk '$1 == "colabsfm_jobs_running" { print $2 }' <<< "$m")
        [ "$q" = 0 ] && [ "$r" = 0 ] && break
        sleep 0.5
    done
    local busy
    busy=$(rss "$PID" VmRSS)
    sleep 25
    printf '%-9s start %5s MiB  peak %5s MiB  when done %5s MiB  idle 25 s later %5s MiB\n' \
        "$label" "$start" "$(rss "$PID" VmHWM)" "$busy" "$(rss "$PID" VmRSS)"
    kill "$PID"
    wait "$PID" 2>/dev/null || true
}
echo "$MAPS uploads of $POINTS points each"
run "trim off" --set limits.memory_trim_s=0
run "trim on"
