"""Launch many runs of torchrl-dali train: seeds x variants x context settings (x modalities).

A thin caller of ``torchrl_dali.cli.sweep`` for checkouts: ``python examples/sweep.py ARGS`` is
``torchrl-dali sweep ARGS`` (``--help`` lists the options, the module docstring has examples).
"""

import sys

from torchrl_dali.cli.sweep import main

if __name__ == "__main__":
    sys.exit(main())
