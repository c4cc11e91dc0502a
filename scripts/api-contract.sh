#!/usr/bin/env bash
# The REST contract against a real server: starts `colabsfm serve` (release build) on a free
# loopback port with a fresh data folder and one user key, uploads two generated maps, checks
# that /openapi.json is valid OpenAPI 3.1 (openapi-spec-validator), then runs schemathesis
# (every check; settings in scripts/schemathesis.toml) over every operation but the
# never-ending event stream, and prints its summary. Needs pip (installs schemathesis and
# openapi-spec-validator). Exit status: schemathesis's.
#
#   scripts/api-contract.sh [MAX_EXAMPLES]      # default 25 per operation
set -euo pipefail
cd "$(dirname "$0")/.."
EXAMPLES=${1:-25}
python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore \
    "schemathesis==4.32.5" "openapi-spec-validator==0.7.2"
cargo build --release -q --bin colabsfm
BIN=$PWD/target/release/colabsfm
WORK=$(mktemp -d)
trap 'kill "$PID" 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$WORK"' EXIT
KEY=$("$BIN" admin --data-dir "$WORK" create-key contract --create-tenant 2>/dev/null)
"$BIN" serve --data-dir "$WORK" --listen 127.0.0.1:0 > "$WORK/serve.log" 2>&1 &
PID=$!
for _ in $(seq 200); do
    ADDR=$(sed -n 's/^colabsfm listening on //p' "$WORK/serve.log")
    [ -n "$ADDR" ] && break
    sleep 0.1
done
[ -n "${ADDR:-}" ] || { cat "$WORK/serve.log"; exit 1; }
URL=http://$ADDR
"$BIN" dataset synth --out "$WORK/synth" --count 1 --small > /dev/null
export COLABSFM_API_KEY=$KEY COLABSFM_SERVER=$URL
"$BIN" client upload "$WORK/synth/scenes/synth_000" --name a --wait > /dev/null
"$BIN" client upload "$WORK/synth/scenes/synth_000" --name b --no-merge > /dev/null
curl -sf "$URL/openapi.json" > "$WORK/openapi.json"
python3 - "$WORK/openapi.json" <<'PY'
import json, sys
from openapi_spec_validator import validate
doc = json.load(open(sys.argv[1]))
validate(doc)
ops = sum(len(v) for v in doc["paths"].values())
print(f"openapi.json: valid OpenAPI {doc['openapi']}, {len(doc['paths'])} paths, {ops} operations, "
      f"{len(doc['components']['schemas'])} schemas")
PY
cd scripts
schemathesis --config-file schemathesis.toml run "$URL/openapi.json" -H "Authorization: Bearer $KEY" \
    --max-examples "$EXAMPLES" --exclude-path /v1/graph/events --exclude-path /graph/events \
    --request-timeout 30 --no-color 2>&1 | tee "$WORK/schemathesis.log" | sed -n '/FAILURES\|SUMMARY/,$p'
exit "${PIPESTATUS[0]}"
