#!/usr/bin/env bash
# Crash campaign (tests/e2e/chaos.rs, crash_campaign): ROUNDS rounds (default 20) of a mixed
# load from three tenants killed with SIGKILL at a random moment, each followed by
# `colabsfm admin check` and the clients' invariants after a restart. CI runs the same test
# with 3 rounds. Prints one line per round and a summary; exits non-zero on a violation.
#
#   benchmarks/chaos.sh [ROUNDS] [SEED]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/fetch-onnxruntime.sh >/dev/null
COLABSFM_CHAOS_ROUNDS=${1:-20} COLABSFM_CHAOS_SEED=${2:-7} \
    cargo test --release -p colabsfm --test e2e -- chaos::crash_campaign --exact --nocapture
