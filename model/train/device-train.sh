#!/usr/bin/env bash
# One training run of bounded length, on a CUDA GPU or on the CPU: the same script.
#
#   model/train/device-train.sh PACK SECONDS OUT [more colabsfm_train.train arguments]
#
# PACK is a folder written by `python -m colabsfm_train.pack` (train/, val/, init.pt); it must
# lie inside the repository (and be ignored by git) to travel with the working tree. Training
# starts from PACK/init.pt when present, stops after SECONDS of training steps (then validates
# on PACK/val and writes the checkpoint), and writes a checkpoint every 120 s meanwhile, so a
# run cut short still leaves one. OUT receives few, small files (at most 8, each under 16 MiB,
# no deeper than OUT/a/b, easy to copy back from a remote machine): checkpoint.pt (weights, config and
# bookkeeping, no optimiser state: the input of colabsfm_train.export), train.csv, val.csv and
# train.log. The device is cuda when torch sees one, else cpu (DEVICE overrides); PY is the
# Python with torch (default python3; model/train/README.md, "Setup", makes one).
#
# From the repository root; 420 s of training plus the start and the validation fit in 10
# minutes:
#   bash model/train/device-train.sh .pack 420 "$OUT" --fine-labels radius
set -euo pipefail
if [ $# -lt 3 ]; then
    sed -n '2,18p' "$0" >&2
    exit 2
fi
PACK=$(cd "$1" && pwd)
LIMIT=$2
mkdir -p "$3"
OUTDIR=$(cd "$3" && pwd)
shift 3
PY=${PY:-python3}
DEVICE=${DEVICE:-$("$PY" -c 'import torch; print("cuda" if torch.cuda.is_available() else "cpu")')}
THREADS=${THREADS:-$(nproc)}
RUN=$(mktemp -d)
INIT=()
if [ -f "$PACK/init.pt" ]; then INIT=(--init "$PACK/init.pt"); fi
cd "$(dirname "$0")"
echo "device $DEVICE, $THREADS threads, ${LIMIT}s of training, pack $PACK" | tee "$OUTDIR/train.log"
set -o pipefail
PYTHONUNBUFFERED=1 "$PY" -m colabsfm_train.train --data "$PACK/train" "$PACK/val" --run "$RUN" \
    "${INIT[@]}" --device "$DEVICE" --threads "$THREADS" --time-limit "$LIMIT" \
    --checkpoint-seconds 120 --steps 100000000 --val-every 100000000 --points 2048 "$@" 2>&1 \
    | tee -a "$OUTDIR/train.log"
"$PY" - "$RUN/checkpoint.pt" "$OUTDIR/checkpoint.pt" <<'PY'
import sys, torch
ckpt = torch.load(sys.argv[1], weights_only=False, map_location="cpu")
ckpt.pop("optimiser", None)
torch.save(ckpt, sys.argv[2])
print(f"wrote {sys.argv[2]} (step {ckpt['step']}, {ckpt['wall_s']:.0f} s of training)")
PY
cp "$RUN"/train.csv "$RUN"/val.csv "$OUTDIR"/ 2>/dev/null || true
ls -l "$OUTDIR"
