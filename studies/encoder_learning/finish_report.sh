#!/usr/bin/env bash
# The encoder study rerun's report phase, by hand: `torchrl-dali study --phases report` needs every run's
# checkpoint, and the machine restart of 2026-12-23 lost those of the six DALI runs (their episodes, probes and
# instrument output were already written). From the study's OUT folder, with no episode run: IQM per regime with
# CIs and the PoI of DALI-S-χ against every variant (iqm.csv, poi.csv, figures/), the PoI of DALI-S against every
# variant (poi_dali-s.csv, figures/poi_dali-s_*.png), and probe.csv, encoder.csv and summary.md as the report
# phase writes them. Usage: studies/encoder_learning/finish_report.sh [OUT]
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-docs/results/encoder_learning/study}"
export OMP_NUM_THREADS=1
torchrl-dali evaluate --out "$out" --report-only --poi-variant dali-s > /dev/null
mv "$out/poi.csv" "$out/poi_dali-s.csv"
for f in "$out"/figures/poi_*.png; do case $f in *poi_dali-s_*) ;; *) mv "$f" "${f/poi_/poi_dali-s_}";; esac; done
torchrl-dali evaluate --out "$out" --report-only --poi-variant dali-s-x
python - "$out" <<'PY'
import re
import sys
from pathlib import Path

from torchrl_dali.evaluation.analysis.study_report import collect_encoder_figures, collect_probe_scores, write_summary

out = Path(sys.argv[1])
pattern = re.compile(r"ball_in_cup-catch_(.+)_featurized_double_s(\d+)$")
names = {d.name: (pattern.match(d.name)[1], int(pattern.match(d.name)[2])) for d in sorted((out / "probe").iterdir())}
collect_probe_scores(names, out / "probe").to_csv(out / "probe.csv", index=False)
collect_encoder_figures(names, out / "encoder").to_csv(out / "encoder.csv", index=False)
print(f"wrote {out / 'probe.csv'}, {out / 'encoder.csv'}, " + str(write_summary(
    out, probes=collect_probe_scores(names, out / "probe"), encoder=collect_encoder_figures(names, out / "encoder"),
    best_run=None, headline="dali-s-x", baseline="dreamer-dr", cf_variants=["dali-s", "dali-s-x"])))
PY
