#!/usr/bin/env bash
# Coverage-guided fuzzing (cargo fuzz, libFuzzer, nightly) of the decoders clients and operators
# reach: `upload` (ingest::parse: PLY, COLMAP tar, packed, format detection), `colmap_files`
# (loose COLMAP binary/text files of a multipart upload), `multipart` (POST /maps multipart
# bodies, then the upload parser), `register_json` (POST /register bodies), `config` (`--set`
# flags and COLABSFM_* variables through Config::load).
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET ...]     (default 60 s, every target)
#   FUZZ_RUNS=10000000 scripts/fuzz.sh 3600 upload         (stop at that many executions)
#
# Each target starts from server/fuzz/corpus/<target> (committed seeds) plus what earlier runs
# found (target/fuzz-corpus/<target>, not committed). Prints, per target, the executions, the
# coverage (libFuzzer's cov/ft) and the crashes; a crash input is kept under
# target/fuzz-artifacts/<target>/ and makes the script exit 1 (turn it into a regression test
# in the parser's tests). Needs `cargo install cargo-fuzz` and the nightly toolchain. Not run
# by CI.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER=${1:-60}
shift || true
TARGETS=("$@")
[ ${#TARGETS[@]} -eq 0 ] && TARGETS=(upload colmap_files config multipart register_json)
ROOT=$PWD
cargo +nightly fuzz build --fuzz-dir server/fuzz -O
status=0
printf '%-14s %12s %10s %8s %8s %s\n' target execs exec/s cov ft crashes
for t in "${TARGETS[@]}"; do
    work=$ROOT/target/fuzz-corpus/$t
    art=$ROOT/target/fuzz-artifacts/$t
    mkdir -p "$work" "$art"
    log=$ROOT/target/fuzz-$t.log
    set +e
    cargo +nightly fuzz run --fuzz-dir server/fuzz -O "$t" "$work" "server/fuzz/corpus/$t" -- \
        -max_total_time="$SECONDS_PER" -artifact_prefix="$art/" -print_final_stats=1 \
        -rss_limit_mb=4096 -max_len=1048576 ${FUZZ_RUNS:+-runs=$FUZZ_RUNS} >"$log" 2>&1
    rc=$?
    set -e
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    speed=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*')
    ft=$(grep -o 'ft: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*')
    crashes=$(find "$art" -type f | wc -l)
    printf '%-14s %12s %10s %8s %8s %s\n' "$t" "${execs:-?}" "${speed:-?}" "${cov:-?}" "${ft:-?}" "$crashes"
    if [ "$rc" -ne 0 ] || [ "$crashes" -gt 0 ]; then
        status=1
        echo "  $t: libFuzzer exit $rc; see $log and $art" >&2
    fi
done
exit $status
