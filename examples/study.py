"""The CPU-scale study, DALI against Dreamer-DR on ball_in_cup-catch: budget, train, evaluate, report.

A thin caller of ``torchrl_dali.cli.study`` for checkouts: ``python examples/study.py ARGS`` is
``torchrl-dali study ARGS`` (``--help`` lists the options, the module docstring has examples).
"""

import sys

from torchrl_dali.cli.study import main

if __name__ == "__main__":
    sys.exit(main())
