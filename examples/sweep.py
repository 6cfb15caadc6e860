"""Launch many runs of torchrl-dali train: seeds x variants x context settings (x modalities).

    torchrl-dali sweep --task walker-walk --variants dali-s-x dreamer-dr --seeds 0 1 2 \\
        --contexts single_0 double --preset cpu --launcher local --jobs 1
    torchrl-dali sweep ... --launcher submitit --partition gpu --timeout-min 2880 --gpus 1
    torchrl-dali sweep ... --launcher ray --address auto --cpus-per-run 2
    torchrl-dali sweep ... --dry-run           # print the commands only

Every run gets its own directory ``<sweep-dir>/<task>_<variant>_<modality>_<contexts>_s<seed>``
and is started with ``--auto-resume``: launching the same sweep again (or a cluster
requeueing a preempted job) resumes the runs that have a checkpoint and skips the
finished ones. ``submitit`` and ``ray`` are imported only when asked for; neither is a
dependency of torchrl_dali (``pip install submitit`` / ``pip install ray``).
"""

# The command lives in the package (``torchrl_dali.cli.sweep``), so that ``torchrl-dali sweep``
# works after a plain ``pip install``; this script is a thin caller kept for checkouts.
import sys

from torchrl_dali.cli.sweep import main

if __name__ == "__main__":
    sys.exit(main())
