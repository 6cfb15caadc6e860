"""Zero-shot evaluation of trained runs on the evaluation grid, with rliable reports and figures.

    torchrl-dali evaluate runs/a runs/b --out evals/ball_in_cup           # 84 contexts x 50 episodes
    torchrl-dali evaluate runs/a --out evals/quick --quick                # 2 contexts per regime, 2 episodes
    torchrl-dali evaluate dali=runs/a dreamer=runs/b --out evals/x --workers 8 --poi-variant dali
    torchrl-dali evaluate --out evals/ball_in_cup --report-only --reps 5000   # reports of a finished table

Each RUN is a run directory of torchrl-dali train (config.json + checkpoints/state.pt), a
checkpoint file, or LABEL=PATH (the label replaces the variant name in the tables). Every run
is loaded and checked (task, modality, readable checkpoint, physical contexts, the report's
variants and regimes) before any episode runs. Episodes are appended to OUT/results.jsonl as
they finish: rerun the same command after an interruption and it continues where it stopped.
The uniform-random policy is evaluated on the same contexts (the normalised score needs it).
At the end: OUT/results.csv / results.json (the tidy table, normalised), OUT/iqm.csv, OUT/poi.csv
and OUT/figures/*.png (IQM per regime, PoI, heat-maps over the two-factor grid, learning curves).
"""

# The command lives in the package (``torchrl_dali.cli.evaluate``), so that ``torchrl-dali evaluate``
# works after a plain ``pip install``; this script is a thin caller kept for checkouts.
import sys

from torchrl_dali.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
