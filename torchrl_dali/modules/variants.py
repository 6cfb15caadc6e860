"""The seven agents of the paper, one switch each (DESIGN.md §1)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Variant", "VARIANTS", "get_variant", "SHALLOW_INPUTS", "check_shallow_input"]

SOURCES = ("none", "ground_truth", "inferred")
INTEGRATIONS = ("none", "shallow", "deep")
#: Where shallow integration feeds the context: the posterior (paper §4) or the recurrence (the authors' code).
SHALLOW_INPUTS = ("posterior", "recurrence")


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


def check_shallow_input(variant: str | Variant, shallow_input: str, name: str = "shallow_input") -> None:
    """Checks ``shallow_input`` (``AgentConfig.shallow_input``, called ``name`` in errors) for ``variant``.

    Raises:
        ValueError: an unknown value, or ``"recurrence"`` for a variant without shallow integration.

    Examples:
        >>> check_shallow_input("dali-s-x", "recurrence")
        >>> try:
        ...     check_shallow_input("dali-d", "recurrence")
        ... except ValueError as error:
        ...     print(str(error).split("; ")[1])
        variant 'dali-d' has integration 'deep' (use shallow_input='posterior')
    """
    variant = get_variant(variant)
    if shallow_input not in SHALLOW_INPUTS:
        raise ValueError(f"unknown {name} {shallow_input!r}; allowed values are {list(SHALLOW_INPUTS)}")
    if shallow_input != "posterior" and not variant.shallow:
        raise ValueError(
            f"{name}={shallow_input!r} moves the context of a shallow variant from the posterior to the "
            f"recurrence; variant {variant.name!r} has integration {variant.integration!r} "
            f"(use {name}='posterior')"
        )
