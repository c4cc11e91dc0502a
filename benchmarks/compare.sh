#!/usr/bin/env bash
# Registration benchmark on the real reconstructions in ../shared/data/sfm: colabsfm's methods and
# Open3D's FPFH + RANSAC + ICP recipe on the same pairs, in the same run, scored by the same code
# (`colabsfm bench`). Not part of CI (needs ../shared and Open3D).
#
#   benchmarks/compare.sh                  # SCENES, OUT, RUNS, SEED, METHODS overridable from the environment
#
#   # the network's validation: only the scenes it was not trained on (model/weights/README.md)
#   SCENE_DIRS="../shared/data/sfm/megadepth_5014 ../shared/data/sfm/tello_lab_run1" \
#     PAIRS_PER_SCENE=30 SEED=2 benchmarks/compare.sh
#
# Pairs come from `colabsfm dataset make` (trajectory and random-point partials, re-triangulated,
# overlap >= 0.3, each pair in SE(3) and Sim(3)). RANSAC is random: every method runs RUNS times
# with seeds 0..RUNS and the tables show the mean.
set -euo pipefail
cd "$(dirname "$0")/.."
SCENES=${SCENES:-../shared/data/sfm}
OUT=${OUT:-target/bench}
RUNS=${RUNS:-3}
SEED=${SEED:-1}
PAIRS_PER_SCENE=${PAIRS_PER_SCENE:-8}
VENV=${VENV:-target/bench/venv}
METHODS=${METHODS:-fpfh network}
# shellcheck disable=SC2086
SCENE_DIRS=${SCENE_DIRS:-$(ls -d "$SCENES"/*/)}

scripts/fetch-onnxruntime.sh >/dev/null
cargo build --release -p colabsfm
BIN=target/release/colabsfm
mkdir -p "$OUT"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q open3d numpy
fi

rm -rf "$OUT/pairs"
# shellcheck disable=SC2086
"$BIN" dataset make --scenes $SCENE_DIRS --out "$OUT/pairs" \
  --pairs-per-scene "$PAIRS_PER_SCENE" --seed "$SEED" --mode both

for m in $METHODS; do
  echo "== colabsfm $m"
  "$BIN" bench --pairs "$OUT/pairs" --method "$m" --runs "$RUNS" --json-out "$OUT/$m.json" | tee "$OUT/$m.txt"
done
echo "== Open3D FPFH + RANSAC + ICP"
"$VENV/bin/python" benchmarks/open3d_baseline.py --pairs "$OUT/pairs" --out "$OUT/open3d.json" --runs "$RUNS"
"$BIN" bench --pairs "$OUT/pairs" --external "$OUT/open3d.json" --json-out "$OUT/open3d-scored.json" | tee "$OUT/open3d.txt"
