#!/usr/bin/env bash
# Registration benchmark on the real reconstructions in ../shared/data/sfm: colabsfm's methods and
# Open3D's FPFH + RANSAC + ICP recipe on the same pairs, in the same run, scored by the same code
# (`colabsfm bench`). Not part of CI (needs ../shared and Open3D).
#
#   benchmarks/compare.sh                  # SCENES, OUT, RUNS, SEED overridable from the environment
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

cargo build --release -p colabsfm
BIN=target/release/colabsfm
mkdir -p "$OUT"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q open3d numpy
fi

rm -rf "$OUT/pairs"
"$BIN" dataset make --scenes "$SCENES"/*/ --out "$OUT/pairs" \
  --pairs-per-scene "$PAIRS_PER_SCENE" --seed "$SEED" --mode both

echo "== colabsfm fpfh"
"$BIN" bench --pairs "$OUT/pairs" --method fpfh --runs "$RUNS" | tee "$OUT/fpfh.txt"
echo "== Open3D FPFH + RANSAC + ICP"
"$VENV/bin/python" benchmarks/open3d_baseline.py --pairs "$OUT/pairs" --out "$OUT/open3d.json" --runs "$RUNS"
"$BIN" bench --pairs "$OUT/pairs" --external "$OUT/open3d.json" | tee "$OUT/open3d.txt"
