"""The CPU-scale study, DALI against Dreamer-DR on ball_in_cup-catch: budget, train, evaluate, report.

    python examples/study.py --dry-run          # the plan and what is already done
    python examples/study.py --jobs 2           # every phase; rerun after an interruption to continue

See ``torchrl_dali/cli/study.py`` for the phases and docs/results.md for the protocol.
"""

# The command lives in the package (``torchrl_dali.cli.study``, ``torchrl-dali study``); this script is a thin
# caller kept for checkouts.
import sys

from torchrl_dali.cli.study import main

if __name__ == "__main__":
    sys.exit(main())
