"""Analyses of one trained run: the context identifiability probe and the counterfactual analysis.

A thin caller of ``torchrl_dali.cli.analyse`` for checkouts: ``python examples/analyse.py ARGS`` is
``torchrl-dali analyse ARGS`` (``--help`` lists the options, the module docstring has examples).
"""

import sys

from torchrl_dali.cli.analyse import main

if __name__ == "__main__":
    sys.exit(main())
