"""Train any variant on any task / modality / context set, then evaluate it zero-shot.

A thin caller of ``torchrl_dali.cli.train`` for checkouts: ``python examples/train.py ARGS`` is
``torchrl-dali train ARGS`` (``--help`` lists the options, the module docstring has examples).
"""

import sys

from torchrl_dali.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
