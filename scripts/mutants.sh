#!/usr/bin/env bash
# Mutation testing of the code whose mistakes cost the most: the registration pipeline, the
# merge policy and graph, and the store (cargo-mutants from crates.io: `cargo install
# cargo-mutants --locked`). Not part of CI: a weekly or on-demand run. Each mutant rebuilds one
# crate and runs its unit tests, about a minute on 2 cores, so a run is bounded by the files
# and the name filter given:
#
#   scripts/mutants.sh [FILE_GLOB ...]      # default: model/src/merge/*.rs
#   MUTANTS_RE=stability scripts/mutants.sh model/src/merge/evidence.rs
#
# Environment: MUTANTS_RE (only mutants whose name matches), MUTANTS_TIMEOUT (seconds per
# test run, default 120), MUTANTS_OUT (report folder, default target/mutants), MUTANTS_IN_PLACE
# (set: mutate this checkout instead of a copy; faster, as it reuses target/, but never edit
# or commit while it runs), MUTANTS_TESTS (the `cargo test` selection, default `--lib`: the
# crate's unit tests; e.g. `--lib --test graph_fleets` adds an integration test), MUTANTS_SHARD
# (`K/N`: only the K-th of N shards, for a weekly run that covers the whole set in N weeks).
# The report is MUTANTS_OUT/mutants.out/{caught,missed,timeout,
# unviable}.txt; docs/mutants.md keeps the last run's survivors and what was done about each.
set -euo pipefail
cd "$(dirname "$0")/.."
files=("$@")
[ ${#files[@]} -eq 0 ] && files=(model/src/merge/*.rs)
args=(--timeout "${MUTANTS_TIMEOUT:-120}" --output "${MUTANTS_OUT:-target/mutants}")
for f in "${files[@]}"; do args+=(--file "$f"); done
[ -n "${MUTANTS_RE:-}" ] && args+=(--re "$MUTANTS_RE")
[ -n "${MUTANTS_IN_PLACE:-}" ] && args+=(--in-place)
[ -n "${MUTANTS_SHARD:-}" ] && args+=(--shard "$MUTANTS_SHARD")
# Unit tests of the crate that holds the file: the library's for model/, the server's for server/.
package=colabsfm-model
case "${files[0]}" in server/*) package=colabsfm ;; esac
# shellcheck disable=SC2086 # MUTANTS_TESTS is a list of cargo flags
cargo mutants "${args[@]}" --test-package "$package" -- ${MUTANTS_TESTS:---lib}
