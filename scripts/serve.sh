#!/usr/bin/env bash
# The main job: the colabsfm server on its embedded defaults (gRPC + REST on 127.0.0.1:50051,
# SQLite file ./colabsfm-data/colabsfm.db, the bundled network model). Fetches the ONNX Runtime
# library first (once), so the bundled model can run; extra arguments go to `colabsfm serve`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/fetch-onnxruntime.sh >/dev/null
exec cargo run --release -p colabsfm -- serve "$@"
