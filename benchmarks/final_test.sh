#!/usr/bin/env bash
# The final test set: pairs cut from scenes that nothing else here uses (no training, no tuning,
# no release decision), once per cut seed, every method on the same pairs. Prints, per method
# and mode, the mean and the range over the cut seeds of RR, IR and FMR: a method is "above"
# another only where the gap exceeds that range. Reported, never tuned on (docs/figures.md,
# "Evaluation protocol"). Needs ../shared/data/sfm.
#
#   benchmarks/final_test.sh            # SEEDS, PAIRS_PER_SCENE, METHODS, OUT from the environment
set -euo pipefail
cd "$(dirname "$0")/.."
SCENES=${SCENES:-../shared/data/sfm}
FINAL=${FINAL:-systane_box desk_cabinet dining_table llff_fern_like}
SEEDS=${SEEDS:-21 22 23}
PAIRS_PER_SCENE=${PAIRS_PER_SCENE:-10}
METHODS=${METHODS:-fpfh network hybrid}
OUT=${OUT:-target/final-test}
scripts/fetch-onnxruntime.sh >/dev/null
cargo build --release -q --bin colabsfm
BIN=target/release/colabsfm
mkdir -p "$OUT"
DIRS=()
for s in $FINAL; do DIRS+=("$SCENES/$s"); done
for seed in $SEEDS; do
    rm -rf "$OUT/cut$seed"
    "$BIN" dataset make --scenes "${DIRS[@]}" --out "$OUT/cut$seed" \
        --pairs-per-scene "$PAIRS_PER_SCENE" --seed "$seed" --mode both > /dev/null
    for m in $METHODS; do
        "$BIN" bench --pairs "$OUT/cut$seed" --method "$m" --json-out "$OUT/cut$seed-$m.json" > /dev/null
        echo "cut seed $seed: $m done"
    done
done
python3 - "$OUT" "$SEEDS" "$METHODS" <<'PY'
import json, sys
out, seeds, methods = sys.argv[1], sys.argv[2].split(), sys.argv[3].split()
def rows(doc):
    # bench --json-out: {"method", "runs": [[row, ...], ...], "mean": [row, ...]}, one row per
    # (mode, scene) plus scene "all".
    return [r for r in doc["mean"] if r["scene"] == "all"]
print(f"final test set, cut seeds {' '.join(seeds)}: mean [min, max] over cuts")
print(f"{'method':>8} {'mode':>5} {'pairs':>5} {'RR %':>20} {'IR %':>20} {'FMR %':>20}")
for m in methods:
    per = {}
    for s in seeds:
        for r in rows(json.load(open(f"{out}/cut{s}-{m}.json"))):
            per.setdefault(r["mode"], []).append(r)
    for mode, rs in per.items():
        def cell(key):
            v = [100 * r["summary"][key] for r in rs]
            return f"{sum(v) / len(v):6.1f} [{min(v):5.1f}, {max(v):5.1f}]"
        n = sum(r["summary"]["count"] for r in rs) // len(rs)
        print(f"{m:>8} {mode:>5} {n:>5} {cell('registration_recall'):>20} "
              f"{cell('mean_inlier_ratio'):>20} {cell('feature_match_recall'):>20}")
PY
