"""Analyses of one trained run: the context identifiability probe and the counterfactual analysis.

    torchrl-dali analyse probe runs/a --out analyses/a               # fit on 20 training contexts, 84 grid
    torchrl-dali analyse probe runs/a --out analyses/a --quick --windows 1 4 16 64
    torchrl-dali analyse counterfactual runs/a --out analyses/a --horizon 64 --multiples 1 2
    torchrl-dali analyse counterfactual runs/walker --out analyses/w --actions policy

``probe`` runs the trained acting policy along evaluation episodes, keeps ``ĉ_t`` (DALI) and the
recurrent state ``h_t`` (every variant), fits ridge probes to the ground-truth context on
the run's training contexts (``--fit-contexts``), scores them on the grid's and writes
OUT/probe.csv (R² per feature, window K, split, level and factor), OUT/probe_by_step.csv and
OUT/figures/probe.png.

``counterfactual`` takes real start states from evaluation episodes, imagines H steps under ``ĉ``
and ``ĉ + Δ e_j`` with the run's world model, classifies original vs counterfactual per
dimension (5-fold CV AUC, bootstrap CIs, permutation tests) and writes OUT/counterfactual.csv,
OUT/counterfactual_tests.csv and OUT/figures/counterfactual_*.png.
"""

# The command lives in the package (``torchrl_dali.cli.analyse``), so that ``torchrl-dali analyse``
# works after a plain ``pip install``; this script is a thin caller kept for checkouts.
import sys

from torchrl_dali.cli.analyse import main

if __name__ == "__main__":
    sys.exit(main())
