#!/usr/bin/env bash
# Copies what the encoder study rerun (docs/results/encoder_study.md) has finished so far into this
# checkout, for committing: its OUT folder (episode log gzip-compressed; the study itself keeps
# appending to the uncompressed one; results.json, the rows of results.csv again, is left out) and
# the record of every finished run (config, scalar logs, the training log without its progress bar). Checkpoints stay under the runs folder, not committed.
# A run retrained after its record was lost has other weights than the evaluated one: its record goes under
# OUT/retrained_<variant>_s<seed>/run instead (RETRAINED: run names, space-separated).
# FOLDER (default study) names the OUT folder under docs/results/encoder_learning/ (final_code: the study on the
# final code).
# Usage: [RETRAINED="NAME ..."] [DRIVER_LOG=FILE] studies/encoder_learning/sync_study.sh [STUDY_CHECKOUT] [RUNS_DIR] [FOLDER]
set -euo pipefail
cd "$(dirname "$0")/../.."
folder="${3:-study}"
src="${1:-/work/wt-study}/docs/results/encoder_learning/$folder" runs="${2:-/work/runs/encoder_study}"
out="docs/results/encoder_learning/$folder"
mkdir -p "$out/runs"
(cd "$src" && find . -type f ! -name results.jsonl ! -name results.csv ! -name results.json ! -name .lock) | while read -r f; do
  mkdir -p "$out/$(dirname "$f")" && cp -p "$src/$f" "$out/$f"
done
[ -f "$src/results.jsonl" ] && gzip -9 -n -c "$src/results.jsonl" > "$out/results.jsonl.gz"
[ -f "$src/results.csv" ] && gzip -9 -n -c "$src/results.csv" > "$out/results.csv.gz"
for run in "$runs"/*/; do
  name=$(basename "$run")
  grep -q '"finished": true' "$run/summary.json" 2>/dev/null || continue
  record="$out/runs/$name"
  case " ${RETRAINED:-} " in *" $name "*)
    short=${name#ball_in_cup-catch_}; short=${short/_featurized_double/}; record="$out/retrained_${short//-/_}/run";; esac
  mkdir -p "$record"
  cp "$run/config.json" "$run/config_history.jsonl" "$run/summary.json" "$record/"
  rm -rf "$record/scalars" && cp -r "$run/logs/scalars" "$record/"
  tr -d '\000' < "$run/stdout.log" | tr '\r' '\n' | grep -v "step/s" > "$record/train.log" || true
done
# The driver's output: the first driver's is study_driver.log (committed; the machine restart at 23:40 UTC on
# 2026-12-23 lost the runs folder); the resumed one's (DRIVER_LOG, default RUNS_DIR/../encoder_study.log; set
# empty for none) is copied as study_driver_resumed.log.
log="${DRIVER_LOG-$runs/../encoder_study.log}"
[ -z "$log" ] || cp "$log" "$out/study_driver_resumed.log" 2>/dev/null || true
du -sh "$out"
