"""``python -m torchrl_dali <command>``: the same as the ``torchrl-dali`` console script."""

import sys

from torchrl_dali.cli import main

if __name__ == "__main__":
    sys.exit(main())
