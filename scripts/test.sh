#!/usr/bin/env bash
# The project's test command (README.md; .ci/run calls it): fetches the ONNX Runtime library that
# the network parity test loads (from the PyPI wheel, once, into target/onnxruntime/), then runs
# every test of the workspace. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/fetch-onnxruntime.sh >/dev/null
exec cargo test --workspace "$@"
