"""Network sizes of the DreamerV3 world model and actor-critic.

``"small"`` is DreamerV3's *small* model (Table B.1), the DALI paper's (Appendix C). ``"tiny"``
shrinks every piece for tests and CPU runs (about 0.2M parameters for Dreamer-DR on featurized
walker), except the forward model's 128 units (32 made ĉ capacity for the state instead of a
context: docs/results/encoder_learning/README.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["ModelSize", "MODEL_SIZES", "get_preset"]


@dataclass(frozen=True)
class ModelSize:
    """Sizes of one DreamerV3 model.

    Attributes:
        deter: width of the deterministic state ``h`` (block-GRU hidden size).
        hidden: width of every MLP layer and of the GRU input projections.
        layers: hidden layers of the encoder, decoder, reward, continue,
            actor and critic MLPs and of the prior predictor.
        stoch: number of categorical latents in ``z``.
        classes: classes per categorical latent.
        cnn_depth: base channel count of the image encoder / decoder.
        blocks: blocks of the block GRU (``deter`` must be divisible by it).
        dyn_layers: block-linear layers inside the GRU.
        posterior_layers: hidden layers of the posterior (representation) MLP.
        num_bins: two-hot bins of the reward and value heads.
        context_hidden: width of DALI's context encoder (paper: 256).
        forward_hidden: width of DALI's forward model (paper: 128).

    Examples:
        >>> from torchrl_dali.modules import ModelSize
        >>> size = ModelSize(deter=32, hidden=32, layers=1, stoch=4, classes=4, cnn_depth=4, blocks=4)
        >>> size.state_dim, size.feature_dim  # z is 4 x 4 one-hot, s = [z, h]
        (16, 48)
    """

    deter: int
    hidden: int
    layers: int
    stoch: int
    classes: int
    cnn_depth: int
    blocks: int = 8
    dyn_layers: int = 1
    posterior_layers: int = 1
    num_bins: int = 255
    context_hidden: int = 256
    forward_hidden: int = 128

    @property
    def state_dim(self) -> int:
        """Size of the flattened one-hot stochastic state ``z``."""
        return self.stoch * self.classes

    @property
    def feature_dim(self) -> int:
        """Size of the model state ``s = [z, h]``."""
        return self.state_dim + self.deter


MODEL_SIZES: dict[str, ModelSize] = {
    "small": ModelSize(deter=512, hidden=512, layers=2, stoch=32, classes=32, cnn_depth=32),
    "tiny": ModelSize(
        deter=64, hidden=64, layers=2, stoch=8, classes=8, cnn_depth=8, blocks=4, context_hidden=32, forward_hidden=128
    ),
}
"""The named model sizes: ``"small"`` (DreamerV3 *small*, the paper's) and ``"tiny"`` (CPU runs, tests).

Not the run presets (``paper``, ``cpu``, ``test``): those are :data:`torchrl_dali.training.config.PRESETS`.

Examples:
    >>> from torchrl_dali.modules import MODEL_SIZES
    >>> sorted(MODEL_SIZES)
    ['small', 'tiny']
    >>> MODEL_SIZES["small"].deter, MODEL_SIZES["small"].stoch, MODEL_SIZES["small"].classes
    (512, 32, 32)
"""


def get_preset(size: str | ModelSize, **overrides) -> ModelSize:
    """The :class:`ModelSize` named ``size`` (or ``size`` itself), with overrides.

    Args:
        size: ``"small"``, ``"tiny"`` or a :class:`ModelSize`.
        **overrides: fields of :class:`ModelSize` to replace.

    Raises:
        ValueError: unknown preset name or field, or a ``deter`` not divisible by ``blocks``.

    Examples:
        >>> get_preset("small").feature_dim
        1536
        >>> get_preset("tiny", deter=32).deter
        32
    """
    if isinstance(size, ModelSize):
        preset = size
    elif size in MODEL_SIZES:
        preset = MODEL_SIZES[size]
    else:
        raise ValueError(f"unknown size preset {size!r}; allowed presets are {sorted(MODEL_SIZES)}")
    fields = {f.name for f in dataclasses.fields(ModelSize)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown ModelSize fields {unknown}; allowed fields are {sorted(fields)}")
    preset = dataclasses.replace(preset, **overrides)
    if preset.deter % preset.blocks:
        raise ValueError(f"deter={preset.deter} must be divisible by blocks={preset.blocks}")
    return preset
