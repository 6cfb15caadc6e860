"""The seven agents of the paper, one switch each (DESIGN.md §1)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "Variant",
    "VARIANTS",
    "get_variant",
    "SHALLOW_INPUTS",
    "check_shallow_input",
    "check_posterior_context_gradient",
    "check_freeze_context",
    "check_context_settings",
]

SOURCES = ("none", "ground_truth", "inferred")
INTEGRATIONS = ("none", "shallow", "deep")
#: Where shallow integration feeds the context: the posterior (paper §4) or the recurrence (the authors' code).
SHALLOW_INPUTS = ("posterior", "recurrence")


@dataclass(frozen=True)
class Variant:
    """Where the context comes from and where it enters.

    Attributes:
        name: the variant's name.
        source: ``"none"`` (Dreamer-DR), ``"ground_truth"`` (cRSSM) or ``"inferred"`` (DALI's ``ĉ``).
        integration: ``"none"``, ``"shallow"`` (posterior input) or ``"deep"`` (GRU, heads, actor, critic).
        lambda_cross: weight of the cross-modal loss (DALI only).

    Examples:
        >>> from torchrl_dali.modules import Variant, get_variant
        >>> get_variant("crssm-s") == Variant("crssm-s", "ground_truth", "shallow")
        True
        >>> v = get_variant("dali-s-x")
        >>> v.learns_context, v.shallow, v.lambda_cross
        (True, True, 1.0)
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
"""The seven variants by name: where the context comes from and where it enters.

Examples:
    >>> from torchrl_dali.modules import VARIANTS
    >>> list(VARIANTS)
    ['dreamer-dr', 'crssm-s', 'crssm-d', 'dali-s', 'dali-s-x', 'dali-d', 'dali-d-x']
    >>> VARIANTS["dali-d-x"].source, VARIANTS["dali-d-x"].integration, VARIANTS["dali-d-x"].lambda_cross
    ('inferred', 'deep', 1.0)
"""


def get_variant(name: str | Variant) -> Variant:
    """The :class:`Variant` called ``name`` (``ValueError`` if unknown).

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
    """Refuses (``ValueError``) an unknown ``shallow_input`` (called ``name``), or ``"recurrence"`` off shallow ones.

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


def _switch(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return value


def check_posterior_context_gradient(
    variant: str | Variant,
    posterior_context_gradient: bool,
    shallow_input: str = "posterior",
    lambda_cross: float | None = None,
    name: str = "posterior_context_gradient",
) -> None:
    """Refuses (``ValueError``) ``posterior_context_gradient`` (called ``name``) unless a bool, and ``True``
    unless ``variant`` learns ``ĉ`` shallowly, in the posterior, with ``lambda_cross > 0`` (``None``: the variant's).

    Examples:
        >>> check_posterior_context_gradient("dali-s-x", True)
        >>> try:
        ...     check_posterior_context_gradient("dali-s", True)
        ... except ValueError as error:
        ...     print(str(error).split("; ")[1])
        variant 'dali-s' has lambda_cross=0.0 (use a χ variant, or lambda_cross > 0)
    """
    variant = get_variant(variant)
    if not _switch(name, posterior_context_gradient):
        return
    lambda_cross = variant.lambda_cross if lambda_cross is None else lambda_cross
    reason = None
    if not (variant.learns_context and variant.shallow):
        reason = f"variant {variant.name!r} has source {variant.source!r} and integration {variant.integration!r}"
        reason += " (use dali-s-x)"
    elif shallow_input != "posterior":
        reason = f"shallow_input={shallow_input!r} keeps ĉ out of the posterior (use shallow_input='posterior')"
    elif not lambda_cross:
        reason = f"variant {variant.name!r} has lambda_cross={lambda_cross} (use a χ variant, or lambda_cross > 0)"
    if reason is not None:
        raise ValueError(
            f"{name}=True lets ĉ's gradient through the shallow posterior into L_cross, which needs a variant "
            f"that learns ĉ with shallow integration, ĉ in the posterior and lambda_cross > 0; {reason}"
        )


def check_freeze_context(
    variant: str | Variant,
    freeze_context: bool,
    posterior_context_gradient: bool = False,
    name: str = "freeze_context",
) -> None:
    """Refuses (``ValueError``) ``freeze_context`` (called ``name``) unless a bool, and ``True`` for a variant
    without a context encoder or with ``posterior_context_gradient`` (which only trains φ).

    Examples:
        >>> check_freeze_context("dali-s-x", True)
        >>> try:
        ...     check_freeze_context("crssm-s", True)
        ... except ValueError as error:
        ...     print(str(error).split("; ")[1])
        variant 'crssm-s' has source 'ground_truth' (use a DALI variant)
    """
    variant = get_variant(variant)
    if not _switch(name, freeze_context):
        return
    reason = None
    if not variant.learns_context:
        reason = f"variant {variant.name!r} has source {variant.source!r} (use a DALI variant)"
    elif posterior_context_gradient:
        reason = "posterior_context_gradient=True trains φ through the posterior (turn one of them off)"
    if reason is not None:
        raise ValueError(
            f"{name}=True keeps the context encoder, forward model and cross-modal maps at their initial "
            f"weights, which needs a variant with a context encoder that is not also trained; {reason}"
        )


#: What each DALI-only ``AgentConfig`` setting does (in :func:`check_context_settings`' order and errors).
_CONTEXT_SETTINGS = {
    "lambda_cross": "weighs L_cross",
    "history": "sets how many steps of window history precede the world-model steps",
    "fd_targets": "chooses where L_FD is taken",
    "fd_context": "chooses which ĉ L_FD reads",
    "cross_targets": "chooses where L_cross is taken",
    "cross_context": "chooses which ĉ L_cross reads",
    "cross_context_norm": "chooses how L_cross reads ĉ's scale",
    "cross_context_weight": "weighs L_cross's ĉ-term",
}


def check_context_settings(
    variant: str | Variant,
    lambda_cross: float | None = None,
    history: int | None = None,
    fd_targets: str | None = None,
    cross_targets: str | None = None,
    prefix: str = "",
    *,
    fd_context: str | None = None,
    cross_context: str | None = None,
    cross_context_norm: str | None = None,
    cross_context_weight: float | None = None,
) -> None:
    """Refuses (``ValueError``, names prefixed by ``prefix``) a context-loss setting ``variant`` would ignore
    (``None``: unset): all need a variant that learns ``ĉ``, the ``cross_*`` ones also ``lambda_cross > 0``,
    ``fd_context="held"`` also ``fd_targets="all"``, ``cross_context="held"`` also ``cross_targets="all"`` (or unset).

    Examples:
        >>> check_context_settings("dali-s", fd_targets="end")
        >>> try:
        ...     check_context_settings("crssm-s", lambda_cross=1.0)
        ... except ValueError as error:
        ...     print(str(error).split("; ")[1].split(" (")[0])
        variant 'crssm-s' has source 'ground_truth' and no context encoder
    """
    variant = get_variant(variant)
    values = (
        lambda_cross,
        history,
        fd_targets,
        fd_context,
        cross_targets,
        cross_context,
        cross_context_norm,
        cross_context_weight,
    )
    for key, value in zip(_CONTEXT_SETTINGS, values, strict=True):
        if value is None or (key == "lambda_cross" and value == 0):
            continue
        reason = None
        if not variant.learns_context:
            reason = f"variant {variant.name!r} has source {variant.source!r} and no context encoder"
            reason += f" (leave {prefix}{key} unset, or use a DALI variant)"
        elif key.startswith("cross_"):
            weight = variant.lambda_cross if lambda_cross is None else lambda_cross
            if not weight:
                reason = f"variant {variant.name!r} has lambda_cross={weight}"
                reason += f" (leave {prefix}{key} unset, or set {prefix}lambda_cross > 0)"
            elif key == "cross_context" and value == "held" and cross_targets == "end":
                reason = f"it gives the segment's first ĉ to every step's z, so it needs {prefix}cross_targets='all'"
                reason += f" (got {cross_targets!r})"
        elif key == "fd_context" and value == "held" and fd_targets == "end":
            reason = f"it gives the segment's first ĉ to every L_FD transition, so it needs {prefix}fd_targets='all'"
            reason += f" (got {fd_targets!r})"
        if reason is not None:
            raise ValueError(f"{prefix}{key}={value!r} {_CONTEXT_SETTINGS[key]}; {reason}")
