"""Which steps of a replay sample get a context, and which of them with gradient (Algorithms 1-4).

A sample ``[*B, T]`` holds ``history`` window-only steps, then the world-model steps. Step ``j``'s
context is the window's ending at ``o_{j+1}`` (the observation whose latent it computes), so its
L_FD transition is ``(o_{j+1}, a_{j+1}) -> o_{j+2}``: only steps ``j <= T - 2`` have one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from torchrl_dali.modules.variants import Variant, get_variant

__all__ = ["ContextSteps", "Spans", "FD_TARGETS", "CROSS_TARGETS", "SOURCES"]

FD_TARGETS = ("all", "end")
CROSS_TARGETS = ("end", "all")
SOURCES = ("none", "ground_truth", "inferred")


class Spans(NamedTuple):
    """The steps of one ``T``-step sample (slices of its time axis; ``None``: not computed).

    Attributes:
        world_model: the world-model steps (context read detached).
        gradient: the steps whose ``ĉ`` is encoded with gradient (covers ``fd`` and ``cross``).
        no_gradient: the other encoded steps (no grad; with ``gradient`` they cover ``world_model``, ``unroll``).
        fd: the steps of L_FD.
        cross: the steps of L_cross: a slice, the segment end (an int) or None.
        unroll: the extra no-grad unroll that gives L_cross's ``z_t``, or None.
        reuse: the world-model pass starts ``K`` steps before the segment end, so it *is* that unroll.
    """

    world_model: slice | None
    gradient: slice | None
    no_gradient: slice | None
    fd: slice | None
    cross: slice | int | None
    unroll: slice | None
    reuse: bool


def position(steps: slice | int, span: slice) -> slice | int:
    """``steps`` as an index into a tensor that holds the steps of ``span``.

    Examples:
        >>> position(slice(5, 8), slice(3, 9)), position(7, slice(3, 9))
        (slice(2, 5, None), 4)
    """
    if isinstance(steps, int):
        return steps - span.start
    return slice(steps.start - span.start, steps.stop - span.start)


@dataclass(frozen=True)
class ContextSteps:
    """Where a variant's context enters the world-model loss, with or without gradient (Algorithms 1-4).

    The world model reads every world-model step's context detached; L_FD trains φ at every step
    with a next transition (``fd_targets="all"``) or at the segment end ``T - 2`` (``"end"``);
    L_cross aligns ``ĉ`` with ``z`` at the segment end (``cross_targets="end"``: ``z`` of an RSSM
    unrolled from zero over the ``K`` steps ending there) or at every such step (``"all"``).

    Args:
        source: ``"none"`` (Dreamer-DR), ``"ground_truth"`` (cRSSM) or ``"inferred"`` (DALI).
        history: leading steps of a sample that only feed context windows.
        window: the context history ``K`` (DALI; 0 otherwise).
        fd_targets: ``"all"`` or ``"end"`` (DALI).
        cross_targets: ``"end"``, ``"all"``, or ``None`` for no L_cross (``lambda_cross = 0``).

    Examples:
        >>> steps = ContextSteps("inferred", history=3, window=4, fd_targets="all", cross_targets="end")
        >>> steps.min_length(5)
        8
        >>> s = steps.spans(10)
        >>> s.world_model, s.fd, s.cross, s.unroll, s.reuse
        (slice(3, 10, None), slice(3, 9, None), 8, slice(5, 9, None), False)
        >>> steps.spans(8).reuse  # the world-model pass starts K steps before the segment end
        True
    """

    source: str
    history: int = 0
    window: int = 0
    fd_targets: str | None = None
    cross_targets: str | None = None

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f"unknown context source {self.source!r}; allowed values are {list(SOURCES)}")
        if not isinstance(self.history, int) or isinstance(self.history, bool) or self.history < 0:
            raise ValueError(f"history must be a non-negative integer, got {self.history!r}")
        inferred = self.source == "inferred"
        if inferred and not (isinstance(self.window, int) and self.window >= 1):
            raise ValueError(f"an inferred context needs a window K >= 1, got {self.window!r}")
        if inferred and self.fd_targets not in FD_TARGETS:
            raise ValueError(f"unknown fd_targets {self.fd_targets!r}; allowed values are {list(FD_TARGETS)}")
        if self.cross_targets is not None and self.cross_targets not in CROSS_TARGETS:
            raise ValueError(f"unknown cross_targets {self.cross_targets!r}; allowed values are {list(CROSS_TARGETS)}")
        if not inferred and (self.fd_targets is not None or self.cross_targets is not None):
            raise ValueError(f"context source {self.source!r} has no context losses (fd_targets / cross_targets)")

    @classmethod
    def for_variant(
        cls,
        variant: str | Variant,
        window: int = 0,
        *,
        history: int | None = None,
        fd_targets: str | None = None,
        cross_targets: str | None = None,
        lambda_cross: float | None = None,
        cross_context: str | None = None,
    ) -> ContextSteps:
        """The steps of a :class:`~torchrl_dali.modules.variants.Variant` (or name) with the world-model loss's
        defaults (``history`` ``K - 1`` or 0, ``"all"``, ``"end"`` when ``lambda_cross > 0``, ``"all"`` with
        ``cross_context="held"``; ``None``: the variant's).

        Examples:
            >>> ContextSteps.for_variant("dali-s-x", window=64)
            ContextSteps(source='inferred', history=63, window=64, fd_targets='all', cross_targets='end')
            >>> ContextSteps.for_variant("crssm-d").spans(4).world_model
            slice(0, 4, None)
        """
        variant = get_variant(variant)
        if not variant.learns_context:
            return cls(variant.source, 0 if history is None else history)
        lambda_cross = variant.lambda_cross if lambda_cross is None else lambda_cross
        return cls(
            variant.source,
            window - 1 if history is None else history,
            window,
            fd_targets or "all",
            (cross_targets or ("all" if cross_context == "held" else "end")) if lambda_cross else None,
        )

    @property
    def cross_at_end(self) -> bool:
        return self.cross_targets == "end"

    @property
    def every_step(self) -> bool:
        """A context loss at every world-model step (one encoder pass with gradient over all of them)."""
        return self.fd_targets == "all" or self.cross_targets == "all"

    def min_length(self, sequence_length: int = 1) -> int:
        """The sample length ``T`` needed for ``sequence_length`` world-model steps (at least :meth:`shortest`'s:
        L_cross at every step needs two world-model steps, L_FD at ``T - 2`` two steps)."""
        length = self.history + max(sequence_length, 2 if self.cross_targets == "all" else 1)
        if self.cross_at_end:  # the K-step unroll ending at T - 2, whose windows reach K - 1 steps further back
            length = max(length, 2 * self.window - 1, self.window + 2)
        return max(length, 2) if self.fd_targets == "end" else length

    def shortest(self) -> int:
        """The shortest sample the loss reads."""
        return self.min_length(1)

    def spans(self, length: int) -> Spans:
        """The :class:`Spans` of a sample of ``length`` steps (at least :meth:`min_length`)."""
        T, H, K = length, self.history, self.window
        if T < self.shortest():
            raise ValueError(f"a sample of {T} steps is shorter than the shortest one, {self.shortest()}")
        if self.source == "none":
            return Spans(None, None, None, None, None, None, False)
        world_model = slice(H, T)
        if self.source == "ground_truth":
            return Spans(world_model, None, None, None, None, None, False)
        reuse = self.cross_at_end and H == T - 1 - K
        unroll = slice(T - 1 - K, T - 1) if self.cross_at_end and not reuse else None
        first = min(H, unroll.start) if unroll is not None else H  # the first step whose ĉ is needed
        if self.every_step:
            # One pass with gradient over the world-model steps (the world model reads it detached).
            gradient, no_gradient = slice(H, T), (slice(first, H) if first < H else None)
        else:
            gradient, no_gradient = slice(T - 2, T - 1), slice(first, T)
        fd = slice(H, T - 1) if self.fd_targets == "all" else slice(T - 2, T - 1)
        cross = {None: None, "end": T - 2, "all": slice(H, T - 1)}[self.cross_targets]
        return Spans(world_model, gradient, no_gradient, fd, cross, unroll, reuse)
