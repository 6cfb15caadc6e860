# Sourced by the encoder screens' drivers (held_context.sh, contexts_per_run.sh, held_cross.sh; long_runs.sh
# uses record_run).
# screen_lanes RUNS OUT JOB...: two lanes, each taking the next unclaimed JOB (NAME_s<seed>) and running
# `torchrl-dali train` (cpu preset, ball_in_cup-catch, `double`, 6,000 env steps, then $TRAIN_ARGS and the
# caller's ${ARGS[NAME]}), then the instrument ($INSTRUMENT_ARGS) into OUT/encoder/JOB and the run's record into
# OUT/runs/JOB. A job with its instrument output is skipped and a cut run resumes (--auto-resume), so a rerun
# continues. Sourcing it sets one torch thread and gives the shell's processes the lower CPU share.

echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1

# record_run RUN_DIR LOG RECORD: a finished run's config, config history and training log without its progress bar.
record_run() {
  mkdir -p "$3" && cp "$1/config.json" "$1/config_history.jsonl" "$3/"
  tr -d '\000' < "$2" | tr '\r' '\n' | grep -v "step/s" > "$3/train.log"
}

_screen_lane() {
  local runs=$1 out=$2 job name seed run
  shift 2
  for job in "$@"; do
    [ -f "$out/encoder/$job/encoder.json" ] && continue
    mkdir "$runs/claims/$job" 2>/dev/null || continue
    name=${job%_s*} seed=${job##*_s} run="$runs/$job"
    # shellcheck disable=SC2086
    torchrl-dali train --task ball_in_cup-catch --preset cpu --contexts double --seed "$seed" \
      --set total_steps=6000 ${TRAIN_ARGS:-} ${ARGS[$name]} --run-dir "$run" --auto-resume >> "$run.log" 2>&1 \
      || { echo "$job: training failed"; continue; }
    # shellcheck disable=SC2086
    torchrl-dali analyse encoder "$run" --out "$out/encoder/$job" --threads 1 ${INSTRUMENT_ARGS:-} \
      > "$out/encoder/$job.log" 2>&1
    record_run "$run" "$run.log" "$out/runs/$job"
    echo "$(date -u +%H:%M:%S) $job done"
  done
}

screen_lanes() {
  local runs=$1 out=$2
  shift 2
  rm -rf "$runs/claims" && mkdir -p "$runs/claims" "$out/encoder" "$out/runs"
  _screen_lane "$runs" "$out" "$@" & _screen_lane "$runs" "$out" "$@" & wait
}
