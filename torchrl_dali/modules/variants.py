"""The seven agents of the paper, one switch each (DESIGN.md §1)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Variant", "VARIANTS", "get_variant"]

SOURCES = ("none", "ground_truth", "inferred")
INTEGRATIONS = ("none", "shallow", "deep")


@dataclass(frozen=True)
class Variant:
    """Where the context comes from and where it enters.

    Attributes:
        name: the variant's name.
        source: ``"none"`` (Dreamer-DR), ``"ground_truth"`` (cRSSM: the env's
            normalised context) or ``"inferred"`` (DALI: ``ĉ`` from the context encoder).
        integration: ``"none"``, ``"shallow"`` (posterior input only) or
            ``"deep"`` (GRU input, reward / continue / decoder, actor and critic).
        lambda_cross: weight of the cross-modal loss (DALI only).
    """

    name: str
    source: str
    integration: str
    lambda_cross: float = 0.0

    @property
    def uses_context(self) -> bool:
        return self.source != "none"

    @property
    def learns_context(self) -> bool:
        return self.source == "inferred"

    @property
    def deep(self) -> bool:
        return self.integration == "deep"

    @property
    def shallow(self) -> bool:
        return self.integration == "shallow"


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("dreamer-dr", "none", "none"),
        Variant("crssm-s", "ground_truth", "shallow"),
        Variant("crssm-d", "ground_truth", "deep"),
        Variant("dali-s", "inferred", "shallow", 0.0),
        Variant("dali-s-x", "inferred", "shallow", 1.0),
        Variant("dali-d", "inferred", "deep", 0.0),
        Variant("dali-d-x", "inferred", "deep", 1.0),
    )
}


def get_variant(name: str | Variant) -> Variant:
    """The :class:`Variant` called ``name``.

    Raises:
        ValueError: unknown name.

    Examples:
        >>> get_variant("dali-s-x")
        Variant(name='dali-s-x', source='inferred', integration='shallow', lambda_cross=1.0)
    """
    if isinstance(name, Variant):
        return name
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; allowed variants are {list(VARIANTS)}")
    return VARIANTS[name]
