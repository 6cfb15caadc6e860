"""Names the commands need before any work (argparse choices and defaults), in a module free of torch, so that
``torchrl-dali <command> --help`` answers without importing torch; the modules that own them re-export them.

>>> from torchrl_dali._constants import TRAIN_PRESETS, REGIMES
>>> TRAIN_PRESETS, REGIMES
(('paper', 'cpu', 'test'), ('interpolate', 'extrapolate', 'mixed'))
"""

from __future__ import annotations

#: Evaluation regimes of a context (see :func:`torchrl_dali.envs.contexts.regime`).
REGIMES = ("interpolate", "extrapolate", "mixed")
#: The seven variants (:data:`torchrl_dali.modules.variants.VARIANTS`, in its order; a test keeps them equal).
VARIANT_NAMES = ("dreamer-dr", "crssm-s", "crssm-d", "dali-s", "dali-s-x", "dali-d", "dali-d-x")
#: The tasks (:data:`torchrl_dali.envs.contexts.TASKS`; a test keeps them equal).
TASK_NAMES = ("ball_in_cup-catch", "walker-walk", "quadruped-walk")
#: Observation modalities of :func:`torchrl_dali.envs.make_env` (a test keeps them equal).
MODALITIES = ("featurized", "pixels")
#: Named context sets of :class:`torchrl_dali.envs.ContextSet` (a test keeps them equal).
CONTEXT_SET_NAMES = ("default", "single_0", "single_1", "double", "evaluation")
#: A run directory's checkpoint folder and its state files, newest first
#: (:class:`torchrl_dali.training.checkpoint.CheckpointManager`).
CHECKPOINT_DIR = "checkpoints"
STATE_FILES = ("state.pt", "state.prev.pt")
#: Training presets of :func:`torchrl_dali.training.config.make_config`.
TRAIN_PRESETS = ("paper", "cpu", "test")
#: Default number of bootstrap resamples of the rliable intervals.
DEFAULT_REPS = 2000
#: The counterfactual's imagined actions: zeros (the paper's Ball-in-Cup figures), the trained actor's, or the
#: episode's own ``a_t ... a_{t+H-2}`` (§5.3's "roll out actions a_{t:t+H}"; what the authors' code imagines).
ACTIONS = ("zero", "policy", "recorded")
#: How the counterfactual's ``Δ_j`` is applied: ``+Δ_j`` at every step (the paper), or ``±Δ_j`` with a random
#: sign per step (the authors' code: github.com/frankroeder/DALI, commit 34374fb,
#: ``contextual_mbrl/dreamer/record_counterfactual_plausibility_obs_dataset.py`` lines 84-85).
SIGNS = ("constant", "random")
#: What a deep model's decoder reads: the context given (``"shifted"`` in a counterfactual, the paper's
#: protocol), or the start state's own ``ĉ`` (``"original"``: the shift acts through the dynamics only).
DECODER_CONTEXTS = ("shifted", "original")
