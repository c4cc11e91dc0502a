#!/usr/bin/env bash
# Fetches the ONNX Runtime shared library that `model::network` loads at run time (ort's
# load-dynamic mode) from the official PyPI wheel, into <repo>/target/onnxruntime/.
# Idempotent: does nothing when the library is already there. Prints the library's path.
# Needs python3 with pip; the wheel is downloaded by pip, never by hand-built URLs.
set -euo pipefail
cd "$(dirname "$0")/.."
version=1.31.1
dir="$PWD/target/onnxruntime"
lib="$dir/libonnxruntime.so.$version"
if [[ -s "$lib" ]]; then
    echo "$lib"
    exit 0
fi
mkdir -p "$dir/wheel"
python3 -m pip download --quiet --no-deps --only-binary=:all: \
    --platform manylinux_2_28_x86_64 --python-version 3.11 \
    "onnxruntime==$version" -d "$dir/wheel" >&2
wheel=$(ls "$dir"/wheel/onnxruntime-"$version"-*.whl | head -n 1)
python3 - "$wheel" "$lib" <<'PY'
import shutil, sys, zipfile
wheel, dest = sys.argv[1], sys.argv[2]
member = "onnxruntime/capi/libonnxruntime.so." + dest.rsplit(".so.", 1)[1]
with zipfile.ZipFile(wheel) as z, z.open(member) as src, open(dest + ".part", "wb") as out:
    shutil.copyfileobj(src, out)
shutil.move(dest + ".part", dest)
PY
rm -rf "$dir/wheel"
echo "$lib"
