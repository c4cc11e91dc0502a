#!/usr/bin/env bash
# A fleet through the real server: uploads every map of a fleet (`colabsfm dataset fleet --out
# DIR`) to one tenant of a fresh `colabsfm serve` on loopback, in a random order, over REST with
# automatic merging on, waits until the last merge job is done, and scores `GET /graph` with
# `colabsfm bench fleet --graph` (pair recall, wrong-pose pairs, false merges, components).
#
#   benchmarks/fleet_server.sh FLEET_DIR [ORDER_SEED]
#
# Prints the upload-to-last-job wall time, when the graph stopped changing (loop closures
# follow the last job), and where the registration time went: the stage timings every stored
# registration keeps, summed by matcher, direction and stage, and the share spent on pairs of
# maps of different places (read from the server's SQLite file). Environment: PORT (default
# 50671), WORKERS (default the server's), SET (extra `--set k=v` flags for serve,
# space-separated), NO_HINTS (set: upload an XR fleet's maps without their device frames),
# DISTRACTORS (fleet folders of other places, space-separated: their maps are uploaded first
# with automatic merging off, as a tenant that already holds them, and any component joining
# them with a fleet map is counted as a false merge) and DISTRACTOR_COUNT (how many of their
# maps, drawn by ORDER_SEED; default all; beyond what they hold, the same maps again under
# other names).
set -euo pipefail
cd "$(dirname "$0")/.."
FLEET=${1:?usage: benchmarks/fleet_server.sh FLEET_DIR [ORDER_SEED]}
SEED=${2:-0}
PORT=${PORT:-50671}
cargo build --release -q --bin colabsfm
BIN=$PWD/target/release/colabsfm
WORK=$(mktemp -d)
trap 'kill "$PID" 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$WORK"' EXIT

KEY=$("$BIN" admin --data-dir "$WORK" create-key fleet --create-tenant)
ARGS=(serve --data-dir "$WORK" --listen "127.0.0.1:$PORT")
[ -n "${WORKERS:-}" ] && ARGS+=(--workers "$WORKERS")
for kv in ${SET:-}; do ARGS+=(--set "$kv"); done
"$BIN" "${ARGS[@]}" > "$WORK/serve.log" 2>&1 &
PID=$!
for _ in $(seq 100); do
    grep -q "listening on" "$WORK/serve.log" && break
    sleep 0.1
done
URL="http://127.0.0.1:$PORT"

# The upload order: the fleet's map names shuffled by ORDER_SEED.
mapfile -t NAMES < <(ls "$FLEET/maps" | python3 -c "
import random, sys
names = sys.stdin.read().split()
random.Random($SEED).shuffle(names)
print('\n'.join(names))")

# XR fleets (`dataset fleet --xr`): each map's device frame from truth.json as upload query
# arguments (up=x,y,z&metric=true), unless NO_HINTS=1.
declare -A HINT
if [ -z "${NO_HINTS:-}" ]; then
    while IFS=$'\t' read -r name hint; do HINT[$name]=$hint; done < <(python3 -c "
import json, sys
for m in json.load(open('$FLEET/truth.json'))['maps']:
    f = m.get('device_frame')
    if f:
        up = ','.join(repr(c) for c in f['up'])
        print(m['name'] + '\t&up=' + up + '&metric=' + ('true' if f['metric'] else 'false'))")
fi

# Maps of other places the tenant already holds: uploaded first, without merging.
if [ -n "${DISTRACTORS:-}" ]; then
    mapfile -t OTHERS < <(k=0; for d in $DISTRACTORS; do
        for n in $(ls "$d/maps"); do echo "$d/maps/$n d${k}_$n"; done; k=$((k + 1)); done |
        python3 -c "
import random, sys
lines = sys.stdin.read().splitlines()
random.Random($SEED).shuffle(lines)
count = int('${DISTRACTOR_COUNT:-0}') or len(lines)
# More than the folders hold: the same maps again under new names (repeat r: suffix _r<r>).
out = [lines[i % len(lines)] + ('' if i < len(lines) else f'_r{i // len(lines)}')
       for i in range(count)]
print('\n'.join(out))")
    t0=$(date +%s.%N)
    for line in "${OTHERS[@]}"; do
        read -r dir name <<< "$line"
        tar -C "$dir" -cf "$WORK/other.tar" .
        code=$(curl -s -o /dev/null -w '%{http_code}' -H "authorization: Bearer $KEY" \
            --data-binary "@$WORK/other.tar" "$URL/maps?name=$name&format=colmap&auto_merge=false")
        [ "$code" = 201 ] || { echo "upload of $name answered $code" >&2; exit 1; }
    done
    python3 -c "print(f'stored ${#OTHERS[@]} maps of other places first, in {$(date +%s.%N) - $t0:.1f} s')"
fi

start=$(date +%s.%N)
retries=0
for name in "${NAMES[@]}"; do
    tar -C "$FLEET/maps/$name" -cf "$WORK/$name.tar" .
    # A full queue answers 429 with Retry-After: wait and send again, as a client should.
    while true; do
        code=$(curl -s -o "$WORK/answer" -D "$WORK/headers" -w '%{http_code}' \
            -H "authorization: Bearer $KEY" --data-binary "@$WORK/$name.tar" \
            "$URL/maps?name=$name&format=colmap${HINT[$name]:-}")
        [ "$code" = 201 ] && break
        # A quota (`quota.*`) is not a busy server: waiting would not help.
        if [ "$code" != 429 ] || grep -q "quota\." "$WORK/answer"; then
            echo "upload of $name answered $code: $(cat "$WORK/answer")" >&2
            exit 1
        fi
        retries=$((retries + 1))
        sleep "$(awk 'tolower($1) == "retry-after:" { print $2 + 0 }' "$WORK/headers")"
    done
done
echo "uploads retried after 429: $retries"
# Done when no job is queued or running.
while true; do
    m=$(curl -sf "$URL/metrics")
    q=$(awk '$1 == "colabsfm_jobs_queued" { print $2 }' <<< "$m")
    r=$(awk '$1 == "colabsfm_jobs_running" { print $2 }' <<< "$m")
    [ "$q" = 0 ] && [ "$r" = 0 ] && break
    sleep 0.2
done
end=$(date +%s.%N)
# Loop closures are stored just after the last job is done: score the graph once two reads
# half a second apart agree.
curl -sf -H "authorization: Bearer $KEY" "$URL/graph" > "$WORK/graph.json"
while true; do
    sleep 0.5
    curl -sf -H "authorization: Bearer $KEY" "$URL/graph" > "$WORK/graph2.json"
    cmp -s "$WORK/graph.json" "$WORK/graph2.json" && break
    mv "$WORK/graph2.json" "$WORK/graph.json"
done
settled=$(date +%s.%N)
python3 -c "print(f'{len(\"${NAMES[*]}\".split())} uploads, last job done after {$end - $start:.1f} s, graph settled after {$settled - $start:.1f} s')"
"$BIN" bench fleet --fleet "$FLEET" --graph "$WORK/graph.json"
if [ -n "${DISTRACTORS:-}" ]; then
    python3 - "$WORK/graph.json" "$FLEET/truth.json" <<'PY'
import collections, json, sys
fleet = {m["name"] for m in json.load(open(sys.argv[2]))["maps"]}
kinds = collections.defaultdict(set)
for g in json.load(open(sys.argv[1]))["graphs"]:
    for n in g["nodes"]:
        kinds[n["component_id"]].add("fleet" if n["name"] in fleet else "other")
print(f"components joining fleet maps with maps of other places: {sum(k == {'fleet', 'other'} for k in kinds.values())}")
PY
fi
# Stop the server before reading its SQLite file, so that nothing writes while it is read.
kill "$PID" 2>/dev/null || true
wait "$PID" 2>/dev/null || true
python3 - "$WORK/colabsfm.db" "$FLEET/truth.json" <<'PY'
import collections, json, sqlite3, sys
db = sqlite3.connect(sys.argv[1])
place = {m["name"]: m["place"] for m in json.load(open(sys.argv[2]))["maps"]}
names = dict(db.execute("SELECT id, name FROM maps"))
by = collections.defaultdict(collections.Counter)
jobs = collections.Counter()
for src, tgt, timings, origin in db.execute(
        "SELECT source_map_id, target_map_id, timings, origin FROM registrations"):
    if origin == "closure":
        continue
    same = place.get(names.get(src)) == place.get(names.get(tgt))
    pair = "same place" if same else "different places"
    jobs[pair] += 1
    for t in json.loads(timings or "[]"):
        # Top-level stages only ("network/match@0.7", not its "…/coarse_fine" part).
        stage = t["stage"]
        direction = "reverse" if stage.startswith("reverse ") else "forward"
        stage = stage.removeprefix("reverse ")
        if stage.count("/") != 1:
            continue
        matcher, step = stage.split("/")
        s = t["ms"] / 1e3
        by["matcher"][matcher] += s
        by["direction"][direction] += s
        by["stage"][step.split("@")[0]] += s
        by["pair"][pair] += s
total = sum(by["matcher"].values())
print(f"registration time: {total:.1f} s over {sum(jobs.values())} jobs (summed over workers)")
for what, c in by.items():
    parts = ", ".join(f"{k} {v / total:.0%}" for k, v in c.most_common())
    print(f"  by {what}: {parts}")
print("  jobs: " + ", ".join(f"{k} {v}" for k, v in jobs.most_common()))
PY
