"""Physical contexts (``{"gravity": 9.81, "string_length": 0.3}``): the paper's features (Table 4), the
training sets, the 84-context evaluation grid and the regime labels. Nothing here touches MuJoCo."""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from torchrl_dali import _constants

__all__ = [
    "ContextFeature",
    "ContextSet",
    "TASKS",
    "CONTEXT_SET_NAMES",
    "REGIMES",
    "task_features",
    "feature_names",
    "default_context",
    "validate_context",
    "regime",
    "normalize_context",
]

REGIMES = _constants.REGIMES  # (torch-free there, for the commands' --help)
"""The regime labels of :func:`regime`, in the order reports show them.

Examples:
    >>> from torchrl_dali.envs import REGIMES, regime
    >>> REGIMES
    ('interpolate', 'extrapolate', 'mixed')
"""
_TOLERANCE = 1e-6  # relative; float32 has about 7 significant digits
#: dm_control seeds a ``numpy.random.RandomState``, which takes ``[0, 2**32 - 1]``.
MAX_SEED = 2**32 - 1
CONTEXT_SET_NAMES = _constants.CONTEXT_SET_NAMES
"""The names :meth:`ContextSet.from_name` (and ``make_env(contexts=...)``) accepts (docs/envs.md, "Context sets").

Examples:
    >>> from torchrl_dali.envs import CONTEXT_SET_NAMES, ContextSet
    >>> CONTEXT_SET_NAMES
    ('default', 'single_0', 'single_1', 'double', 'evaluation')
    >>> [len(ContextSet.from_name("walker-walk", name)) for name in CONTEXT_SET_NAMES]
    [1, 100, 100, 100, 84]
"""


def check_int(name: str, value, *, minimum: int, maximum: int | None = None) -> int:
    """``value`` as an ``int`` (not a bool or float), or a ``ValueError`` naming ``name``, the value and the range."""
    allowed = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if not ok or value < minimum or (maximum is not None and value > maximum):
        raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")
    return int(value)


def check_positive(name: str, value, *, optional: bool = False):
    """``value`` if it is a positive ``int`` (or ``None`` with ``optional``), else a ``ValueError`` naming it."""
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be {'None or ' if optional else ''}a positive integer, got {value!r}")
    return value


@dataclass(frozen=True)
class ContextFeature:
    """One physical context feature: its default, closed ``train`` range, ``extrapolate`` bounds (the range is
    ``[extrapolate[0], train[0]) ∪ (train[1], extrapolate[1]]``), allowed values (``lower_bound``, included or
    not, to ``upper_bound``: what the task's simulation runs, ``bounds_reason`` says why) and evaluation grid
    values (inside / outside ``train``, and the two-factor product's coarse ones); docs/envs.md.

    Examples:
        >>> from torchrl_dali.envs import task_features
        >>> gravity = task_features("walker-walk")[0]
        >>> gravity.name, gravity.default, gravity.train, gravity.extrapolate
        ('gravity', 9.81, (4.9, 14.7), (0.98, 19.6))
        >>> gravity.in_train_range(3.0), gravity.allowed_range
        (False, '(0.0, 100.0]')
    """

    name: str
    default: float
    train: tuple[float, float]
    extrapolate: tuple[float, float]
    lower_bound: float
    lower_bound_inclusive: bool
    grid_interpolate: tuple[float, ...]
    grid_extrapolate: tuple[float, ...]
    grid_coarse: tuple[float, ...]
    upper_bound: float = math.inf
    bounds_reason: str = ""

    @property
    def grid_values(self) -> tuple[float, ...]:
        """The single-factor sweep: interpolate and extrapolate values, sorted."""
        return tuple(sorted(self.grid_interpolate + self.grid_extrapolate))

    def in_train_range(self, value: float) -> bool:
        low, high = self.train
        # tolerant to float32 round trips of the range ends (the env writes float32)
        return low - _TOLERANCE * abs(low) <= value <= high + _TOLERANCE * abs(high)

    def is_default(self, value: float) -> bool:
        return math.isclose(value, self.default, rel_tol=_TOLERANCE)

    @property
    def allowed_range(self) -> str:
        """The allowed values as an interval, e.g. ``"(0.0, 100.0]"``."""
        return f"{'[' if self.lower_bound_inclusive else '('}{self.lower_bound}, {self.upper_bound}]"

    def check(self, value: float) -> float:
        """``value`` as a float, or a ``ValueError`` if it is not an allowed, finite number (nor a bool or string)."""
        if isinstance(value, (bool, np.bool_, str, bytes)) or (
            isinstance(value, torch.Tensor) and value.dtype == torch.bool
        ):
            raise ValueError(f"context feature {self.name!r} must be a number, got {value!r}")
        try:
            value = float(value)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"context feature {self.name!r} must be a number, got {value!r}") from None
        above = value >= self.lower_bound if self.lower_bound_inclusive else value > self.lower_bound
        if not (math.isfinite(value) and above and value <= self.upper_bound):
            reason = f" ({self.bounds_reason})" if self.bounds_reason else ""
            raise ValueError(
                f"non-physical value {value!r} for context feature {self.name!r}: "
                f"allowed values are finite and in {self.allowed_range}{reason}"
            )
        return value


GRAVITY = ContextFeature(
    name="gravity",
    default=9.81,
    train=(4.9, 14.7),
    extrapolate=(0.98, 19.6),
    lower_bound=0.0,
    lower_bound_inclusive=False,
    grid_interpolate=(4.9, 7.35, 9.81, 12.25, 14.7),
    grid_extrapolate=(0.98, 1.715, 2.45, 3.185, 3.92, 15.68, 16.66, 17.64, 18.62, 19.6),
    grid_coarse=(4.9, 14.7, 0.98, 2.45, 3.92, 15.68, 17.64, 19.6),
    upper_bound=100.0,
    bounds_reason="up to about 10 g, five times the paper's largest value; every task fails with "
    "mjWARN_BADQACC at 1e12",
)
STRING_LENGTH = ContextFeature(
    name="string_length",
    default=0.3,
    train=(0.15, 0.45),
    extrapolate=(0.03, 0.6),
    lower_bound=0.025,
    lower_bound_inclusive=True,
    grid_interpolate=(0.15, 0.225, 0.3, 0.375, 0.45),
    grid_extrapolate=(0.03, 0.06, 0.09, 0.12, 0.48, 0.51, 0.54, 0.57, 0.6),
    grid_coarse=(0.15, 0.45, 0.03, 0.09, 0.48, 0.54, 0.6),
    upper_bound=0.9,
    bounds_reason="a string shorter than the ball's radius holds the ball inside the cup; the task draws "
    "the ball's start at most 1 - L above the floor: from 0.975 never without a collision",
)
ACTUATOR_STRENGTH = ContextFeature(
    name="actuator_strength",
    default=1.0,
    train=(0.5, 1.5),
    extrapolate=(0.1, 2.0),
    lower_bound=0.0,
    lower_bound_inclusive=True,
    grid_interpolate=(0.5, 0.75, 1.0, 1.25, 1.5),
    grid_extrapolate=(0.1, 0.2, 0.3, 0.4, 1.6, 1.7, 1.8, 1.9, 2.0),
    grid_coarse=(0.5, 1.5, 0.1, 0.3, 1.6, 1.8, 2.0),
    upper_bound=5.0,
    bounds_reason="walker-walk episodes fail with mjWARN_BADQACC from about 10",
)
# quadruped's actuators are position servos: their stiffness grows with the gear squared.
QUADRUPED_ACTUATOR_STRENGTH = dataclasses.replace(
    ACTUATOR_STRENGTH,
    upper_bound=2.5,
    bounds_reason="quadruped-walk's position servos stiffen with the strength squared; its episodes fail "
    "with mjWARN_BADQACC from about 2.7 to 2.8",
)

TASKS: dict[str, tuple[ContextFeature, ...]] = {
    "ball_in_cup-catch": (GRAVITY, STRING_LENGTH),
    "walker-walk": (GRAVITY, ACTUATOR_STRENGTH),
    "quadruped-walk": (GRAVITY, QUADRUPED_ACTUATOR_STRENGTH),
}
"""The contextual tasks, ``"<domain>-<task>"``, and their features in order (docs/envs.md).

Examples:
    >>> from torchrl_dali.envs import TASKS
    >>> sorted(TASKS)
    ['ball_in_cup-catch', 'quadruped-walk', 'walker-walk']
    >>> [(f.name, f.train) for f in TASKS["ball_in_cup-catch"]]
    [('gravity', (4.9, 14.7)), ('string_length', (0.15, 0.45))]
"""


def task_features(task: str) -> tuple[ContextFeature, ...]:
    """The context features of ``task``, in their canonical order.

    Raises:
        ValueError: an unknown task.

    Examples:
        >>> from torchrl_dali.envs import task_features
        >>> [f.name for f in task_features("ball_in_cup-catch")]
        ['gravity', 'string_length']
    """
    try:
        return TASKS[task]
    except KeyError:
        raise ValueError(f"unknown task {task!r}; allowed tasks are {sorted(TASKS)}") from None


def feature_names(task: str) -> tuple[str, ...]:
    """The names of ``task``'s context features, in their canonical order (the order of every tensor).

    Examples:
        >>> from torchrl_dali.envs import feature_names
        >>> feature_names("walker-walk")
        ('gravity', 'actuator_strength')
    """
    return tuple(f.name for f in task_features(task))


def default_context(task: str) -> dict[str, float]:
    """The context of the unmodified dm_control task.

    Examples:
        >>> from torchrl_dali.envs import default_context
        >>> default_context("ball_in_cup-catch")
        {'gravity': 9.81, 'string_length': 0.3}
    """
    return {f.name: f.default for f in task_features(task)}


def validate_context(task: str, context: Mapping[str, float]) -> dict[str, float]:
    """Checks a (possibly partial) context and completes it with defaults.

    Raises:
        TypeError: ``context`` is not a mapping.
        ValueError: a feature the task does not have, or a value that is not an allowed number.

    Examples:
        >>> from torchrl_dali.envs import validate_context
        >>> validate_context("walker-walk", {"gravity": 3.0})
        {'gravity': 3.0, 'actuator_strength': 1.0}
        >>> validate_context("walker-walk", {"gravity": 0.0})
        Traceback (most recent call last):
        ...
        ValueError: non-physical value 0.0 for context feature 'gravity': allowed values are ...
    """
    features = task_features(task)
    if not isinstance(context, Mapping):
        raise TypeError(f"a context must be a mapping {{feature: value}}, got {context!r}")
    allowed = [f.name for f in features]
    unknown = [name for name in context if name not in allowed]
    if unknown:
        raise ValueError(f"context features {unknown} do not exist for task {task!r}; allowed features are {allowed}")
    return {f.name: f.check(context.get(f.name, f.default)) for f in features}


def regime(task: str, context: Mapping[str, float]) -> str:
    """Labels a context ``"interpolate"`` (every feature in its training range), ``"mixed"`` (two features off
    their defaults, exactly one out of range) or ``"extrapolate"`` (everything else).

    Examples:
        >>> from torchrl_dali.envs import regime
        >>> regime("walker-walk", {"gravity": 12.0}), regime("walker-walk", {"gravity": 19.6})
        ('interpolate', 'extrapolate')
        >>> regime("walker-walk", {"gravity": 19.6, "actuator_strength": 1.5})
        'mixed'
    """
    features = task_features(task)
    context = validate_context(task, context)
    out = [f for f in features if not f.in_train_range(context[f.name])]
    varied = [f for f in features if not f.is_default(context[f.name])]
    if not out:
        return "interpolate"
    if len(out) == 1 and len(varied) >= 2:
        return "mixed"
    return "extrapolate"


def normalize_context(task: str, values: torch.Tensor) -> torch.Tensor:
    """Maps raw context values (``[..., n_features]``) to ``[-1, 1]`` over the training ranges (linearly).

    Raises:
        ValueError: the last dimension is not the task's number of features.

    Examples:
        >>> import torch
        >>> from torchrl_dali.envs import normalize_context
        >>> normalize_context("walker-walk", torch.tensor([[4.9, 0.5], [14.7, 1.0], [19.6, 2.0]]))
        tensor([[-1.0000, -1.0000],
                [ 1.0000,  0.0000],
                [ 2.0000,  2.0000]])
    """
    features = task_features(task)
    if values.shape[-1] != len(features):
        raise ValueError(
            f"expected {len(features)} context features for {task!r} "
            f"({[f.name for f in features]}), got a last dimension of {values.shape[-1]}"
        )
    low = values.new_tensor([f.train[0] for f in features])
    high = values.new_tensor([f.train[1] for f in features])
    return 2 * (values - low) / (high - low) - 1


def _as_context_list(contexts) -> list:
    """``contexts`` as a list of mappings; a lone mapping, a string or a non-iterable is a clear error."""
    allowed = "a list of {feature: value} mappings, e.g. [{'gravity': 3.0}]"
    if isinstance(contexts, Mapping):
        raise TypeError(f"contexts must be {allowed}, got the single mapping {contexts!r}: wrap it in a list")
    if isinstance(contexts, (str, bytes)) or not isinstance(contexts, Iterable):
        raise TypeError(f"contexts must be {allowed}, got {contexts!r}")
    contexts = list(contexts)
    wrong = [c for c in contexts if not isinstance(c, Mapping)]
    if wrong:
        raise TypeError(f"contexts must be {allowed}; {wrong[0]!r} is not a mapping")
    return contexts


class ContextSet(Sequence):
    """An ordered, validated list of complete contexts for one task.

    Build one from a name (:meth:`from_name`), the evaluation grid (:meth:`evaluation_grid`) or a list of
    (possibly partial) mappings; missing features take their default value.

    Examples:
        >>> from torchrl_dali.envs import ContextSet
        >>> cs = ContextSet("walker-walk", [{"gravity": 3.0}, {"actuator_strength": 1.2}])
        >>> cs[0]
        {'gravity': 3.0, 'actuator_strength': 1.0}
        >>> cs.regimes
        ('extrapolate', 'interpolate')
        >>> ContextSet.evaluation_grid("ball_in_cup-catch").regime_counts()
        {'interpolate': 13, 'extrapolate': 49, 'mixed': 22}
    """

    def __init__(self, task: str, contexts: Iterable[Mapping[str, float]]):
        self.task = task
        self.features = task_features(task)
        self._contexts = tuple(validate_context(task, c) for c in _as_context_list(contexts))
        if not self._contexts:
            raise ValueError(f"a context set for {task!r} needs at least one context")

    @classmethod
    def from_name(cls, task: str, name: str, *, num_contexts: int = 100, seed: int = 0) -> ContextSet:
        """One of the paper's settings.

        ``"default"``: the unmodified task. ``"single_0"`` / ``"single_1"``: ``num_contexts`` values of the
        first / second feature, uniform in its training range, the other at default. ``"double"``: pairs
        uniform in the product of the ranges. ``"evaluation"``: :meth:`evaluation_grid`. Draws use
        ``numpy.random.default_rng([seed, <index of name>])``: reproducible, the sampled sets independent.
        """
        features = task_features(task)
        num_contexts = check_int("num_contexts", num_contexts, minimum=1)
        seed = check_int("context seed", seed, minimum=0)
        if name == "default":
            return cls(task, [{}])
        if name == "evaluation":
            return cls.evaluation_grid(task)
        varied = {"single_0": features[:1], "single_1": features[1:2], "double": features}
        if name not in varied:
            raise ValueError(f"unknown context set {name!r}; allowed names are {list(CONTEXT_SET_NAMES)}")
        rng = np.random.default_rng([seed, CONTEXT_SET_NAMES.index(name)])
        draws = {f.name: rng.uniform(*f.train, size=num_contexts) for f in varied[name]}
        return cls(task, [{k: float(v[i]) for k, v in draws.items()} for i in range(num_contexts)])

    @classmethod
    def evaluation_grid(cls, task: str) -> ContextSet:
        """The reference protocol's 84 contexts: the first feature's sweep (default included), the second's
        without its default, then the product of both coarse value sets."""
        first, second = task_features(task)
        contexts = [{first.name: v} for v in first.grid_values]
        contexts += [{second.name: v} for v in second.grid_values if v != second.default]
        contexts += [{first.name: a, second.name: b} for a in first.grid_coarse for b in second.grid_coarse]
        return cls(task, contexts)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    @property
    def regimes(self) -> tuple[str, ...]:
        return tuple(regime(self.task, c) for c in self._contexts)

    def regime_counts(self) -> dict[str, int]:
        labels = self.regimes
        return {r: labels.count(r) for r in REGIMES}

    def as_tensor(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """The contexts as a ``[len(self), n_features]`` tensor."""
        return torch.tensor([[c[n] for n in self.names] for c in self._contexts], dtype=dtype)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return ContextSet(self.task, self._contexts[index])
        return dict(self._contexts[index])

    def __len__(self) -> int:
        return len(self._contexts)

    def __eq__(self, other) -> bool:
        return isinstance(other, ContextSet) and other.task == self.task and other._contexts == self._contexts

    def __repr__(self) -> str:
        return f"ContextSet(task={self.task!r}, num_contexts={len(self)}, features={list(self.names)})"
