"""Zero-shot evaluation of trained runs on the evaluation grid, with rliable reports and figures.

A thin caller of ``torchrl_dali.cli.evaluate`` for checkouts: ``python examples/evaluate.py ARGS`` is
``torchrl-dali evaluate ARGS`` (``--help`` lists the options, the module docstring has examples).
"""

import sys

from torchrl_dali.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
