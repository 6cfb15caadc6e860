"""Train any variant on any task / modality / context set, then evaluate it zero-shot.

    torchrl-dali train --variant dali-s-x --task ball_in_cup-catch --preset cpu
    torchrl-dali train --variant dreamer-dr --task walker-walk --contexts single_0 \\
        --set batch_size=8 --set agent.lr_context=3e-4
    torchrl-dali train --run-dir runs/my_run --resume          # continue a killed run
    torchrl-dali train --preset cpu --set num_envs=2 --set total_steps=3000   # two envs in lockstep

Every hyper-parameter lives in ``torchrl_dali.training.config.TrainConfig``; ``--preset``
picks a size (``paper``: DreamerV3 small with the paper's schedule; ``cpu``: a tiny model,
minutes on a laptop; ``test``: seconds) and ``--set key=value`` changes any field
(``model.<field>``, ``agent.<field>`` for the nested ones). ``--show-config`` prints the
resolved config and exits. Ctrl-C (or SIGTERM) stops at the next episode boundary after
writing a checkpoint; ``--resume`` continues from the last one.

After training, the policy runs deterministically on a few Interpolate and Extrapolate
contexts of the task's evaluation grid and the returns are printed per regime.
"""

# The command lives in the package (``torchrl_dali.cli.train``), so that ``torchrl-dali train``
# works after a plain ``pip install``; this script is a thin caller kept for checkouts.
import sys

from torchrl_dali.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
