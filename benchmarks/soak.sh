#!/usr/bin/env bash
# Soak run (tests/e2e/chaos.rs, soak_rss_plateaus, ignored by CI): SECONDS (default 600) of
# uploads with automatic merging, graph reads and deletions (at most 20 maps per tenant, two
# tenants) against one server, printing its RSS every 10 s; fails when the last third's RSS
# exceeds the middle third's by more than 10 % + 16 MiB.
#
#   benchmarks/soak.sh [SECONDS]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/fetch-onnxruntime.sh >/dev/null
COLABSFM_SOAK_S=${1:-600} \
    cargo test --release -p colabsfm --test e2e -- chaos::soak_rss_plateaus --exact \
    --ignored --nocapture
