#!/usr/bin/env bash
# The fleet suite: twelve fleets cut from nineteen real scenes, each uploaded in a random order
# to a fresh server with defaults (benchmarks/fleet_server.sh), and one table of what a new user
# would see: pair recall, wrong-pose pairs, false merges, components against places, uploads
# refused with 429, and the time from the first upload to the last job.
#
#   benchmarks/fleet_suite.sh [OUT_DIR]        # default scratch/fleet-suite
#
# The COLMAP reconstructions come from $COLABSFM_SFM_DATA (default ../shared/data/sfm, the data
# folder beside the checkout). Which fleet is which (docs/figures.md, "Evaluation protocol"):
#   report   r8–r10 and the XR cuts xr8–xr9: the four report scenes, no setting chosen on them;
#            e21, e22: the held-out and extra scenes, no setting chosen on them either;
#            big: 11 places of those scenes, up to 9 maps each (≥ 60 maps);
#   tuning   t1, t3 and the XR cut xt1: the scenes the settings were chosen on (for comparison);
#   fooling  f13: generated streets of identical buildings and flat grounds (adversarial).
# The final-test scenes (systane_box, desk_cabinet, dining_table, llff_fern_like) are in none.
# Each fleet folder is made once and kept in OUT_DIR (delete it to cut again); the table is
# printed and written to OUT_DIR/suite.md, each server run's output to OUT_DIR/NAME.log.
# Environment: FLEETS (space-separated names to run, default all), ORDER (upload-order seed,
# default 0), and what fleet_server.sh takes (PORT, WORKERS, SET).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-scratch/fleet-suite}
S=${COLABSFM_SFM_DATA:-../shared/data/sfm}
[ -d "$S" ] || { echo "no $S: set COLABSFM_SFM_DATA to the folder of COLMAP scenes" >&2; exit 2; }
ORDER=${ORDER:-0}
mkdir -p "$OUT"
cargo build --release -q --bin colabsfm
BIN=$PWD/target/release/colabsfm

REPORT="toaster_on_chair office_chair mannequin_jar sevenscenes_heads"
TUNE_A="kumamon_plush thermos_desk marker_pen_table coke_can"
TUNE_B="cat_plush vr_headset beer_can_video cup_video"
EXTRA_A="aerial_city dark_object_on_wood figurine_toy blue_bottle_object"
EXTRA_B="orange_box_desk megadepth_5014 tello_lab_run1 aerial_city"
BIG="$REPORT aerial_city dark_object_on_wood figurine_toy blue_bottle_object orange_box_desk megadepth_5014 tello_lab_run1"

# name | kind | scenes | dataset fleet flags
SUITE=(
    "r8|report|$REPORT|--seed 8"
    "r9|report|$REPORT|--seed 9"
    "r10|report|$REPORT|--seed 10"
    "e21|report|$EXTRA_A|--seed 21"
    "e22|report|$EXTRA_B|--seed 22"
    "big|report|$BIG|--seed 30 --maps-per-place 9"
    "xr8|report, XR hints|$REPORT|--seed 8 --xr"
    "xr9|report, XR hints|$REPORT|--seed 9 --xr"
    "t1|tuning|$TUNE_A|--seed 1"
    "t3|tuning|$TUNE_B|--seed 3"
    "xt1|tuning, XR hints|$TUNE_A|--seed 1 --xr"
    "f13|fooling||--seed 13 --fooling 6"
)

want=" ${FLEETS:-} "
rows=()
for entry in "${SUITE[@]}"; do
    IFS='|' read -r name kind scenes flags <<< "$entry"
    [ -z "${FLEETS:-}" ] || [[ "$want" == *" $name "* ]] || continue
    dir="$OUT/$name"
    if [ ! -f "$dir/truth.json" ]; then
        args=(dataset fleet --out "$dir")
        [[ "$flags" == *--maps-per-place* ]] || args+=(--maps-per-place 6)
        if [ -n "$scenes" ]; then
            args+=(--scenes)
            for s in $scenes; do args+=("$S/$s"); done
        fi
        # shellcheck disable=SC2206 # the flags are words
        args+=($flags)
        "$BIN" "${args[@]}" > "$OUT/$name.cut.log"
    fi
    bash benchmarks/fleet_server.sh "$dir" "$ORDER" > "$OUT/$name.log" 2>&1 ||
        { echo "$name: fleet_server.sh failed, see $OUT/$name.log" >&2; exit 1; }
    row=$(python3 - "$OUT/$name.log" "$dir/truth.json" "$name" "$kind" <<'PY'
import json, re, sys
log = open(sys.argv[1]).read()
truth = json.load(open(sys.argv[2]))
def grab(pattern, default="?"):
    m = re.search(pattern, log)
    return m.group(1) if m else default
maps = len(truth["maps"])
places = len({m["place"] for m in truth["maps"]})
print(" | ".join([
    sys.argv[3], sys.argv[4], f"{maps} / {places}",
    grab(r"pair recall ([\d.]+ % \(\d+/\d+\))"),
    grab(r"wrong-pose pairs (\d+ of \d+)"),
    grab(r"false merges (\d+)"),
    grab(r"components (\d+)"),
    grab(r"uploads retried after 429: (\d+)"),
    grab(r"last job done after ([\d.]+) s"),
]))
PY
)
    echo "$row"
    rows+=("| $row |")
done
{
    echo "| fleet | kind | maps / places | pair recall | wrong-pose pairs (of linked) | false merges | components | uploads refused (429) | s to last job |"
    echo "|---|---|---:|---:|---:|---:|---:|---:|---:|"
    printf '%s\n' "${rows[@]}"
} | tee "$OUT/suite.md"
