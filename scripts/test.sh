#!/usr/bin/env bash
# The project's test command (README.md; .ci/run calls it): fetches the ONNX Runtime library that
# the network parity test loads (from the PyPI wheel, once, into target/onnxruntime/), then runs
# every test of the workspace, and the training package's Python tests that run without PyTorch
# (test_network.py runs too where `import torch` works, else it is named as skipped: PyPI's
# torch wheel for this platform is the CUDA build, several GB). It also installs what the
# console's browser test needs (scripts/setup-console-test.sh: Debian's chromium, playwright-core
# from npm), runs the store's tests and the end-to-end suite a second time on PostgreSQL, the
# store's tests a third time with map geometry in an S3 bucket (s3s-fs), and
# last runs the Python client's tests (clients/python) against the server binary
# cargo built. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/fetch-onnxruntime.sh >/dev/null
bash scripts/setup-console-test.sh
echo "== python: model/train/tests"
export PYTHONPATH=model/train
python3 -m unittest model/train/tests/test_release.py
if python3 -c "import torch, numpy" 2>/dev/null; then
    python3 -m unittest model/train/tests/test_network.py
else
    echo "skipped: model/train/tests/test_network.py (17 tests; needs PyTorch and numpy)"
fi
cargo test --workspace "$@"
# The real-data tests, on the COLMAP models beside the checkout (../shared/data/sfm, or
# $COLABSFM_SFM_DATA) when they are there; without them, skipped and said so.
sfm=${COLABSFM_SFM_DATA:-../shared/data/sfm}
if [ -d "$sfm" ]; then
    echo "== real data: $sfm"
    COLABSFM_SFM_DATA=$(cd "$sfm" && pwd) cargo test --workspace --test formats_real_data "$@" -- --ignored
else
    echo "skipped: model/tests/formats_real_data.rs (no $sfm; set COLABSFM_SFM_DATA)"
fi
# The store's tests and the whole end-to-end suite again, on PostgreSQL (the server at
# 127.0.0.1:5432, else a throwaway cluster: scripts/postgres-for-tests.sh), each test in a
# database of its own.
echo "== PostgreSQL: the store's tests and the end-to-end suite"
pg=$(bash scripts/postgres-for-tests.sh)
COLABSFM_TEST_POSTGRES="$pg" cargo test -p colabsfm --lib store:: "$@"
COLABSFM_TEST_POSTGRES="$pg" cargo test -p colabsfm --test e2e "$@"
# The store's tests once more with map geometry in a real S3-protocol server (s3s-fs from
# crates.io, started by scripts/s3-for-tests.sh).
echo "== S3: the store's tests with map geometry in a bucket"
eval "$(bash scripts/s3-for-tests.sh)"
cargo test -p colabsfm --lib store:: "$@"
# The Python client against the debug server binary cargo test just built (grpcio, protobuf and
# pycolmap from PyPI, pinned in clients/python/requirements-test.txt).
echo "== python: clients/python"
python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore \
    -r clients/python/requirements-test.txt
COLABSFM_BIN="$PWD/target/debug/colabsfm" PYTHONPATH=clients/python \
    python3 -m unittest discover -s clients/python/tests
