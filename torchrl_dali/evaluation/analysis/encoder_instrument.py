"""Has the context encoder learnt the context? Trained weights against initial ones, on data no policy chose.

A random encoder of policy episodes already predicts gravity well, so the instrument scores a run's context
group on fixed random-action episodes (:func:`encoder_dataset`) with its trained and its initial weights: ridge
R² per factor, the forward model's context swap test and ĉ's spread (``torchrl-dali analyse encoder``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_dali.envs.contexts import ContextSet, feature_names, normalize_context
from torchrl_dali.evaluation.analysis.probe import collect_random_episodes
from torchrl_dali.evaluation.rollouts.runs import initial_context_group
from torchrl_dali.linear_probe import r2_score, ridge_probe
from torchrl_dali.objectives.context_diagnostics import FDRows, context_spread, context_swap_test, forward_dynamics_rows

__all__ = [
    "EncoderDataSpec",
    "encoder_dataset",
    "encoder_scores",
    "analyse_encoder",
    "HELD_OUT",
]

#: The splits scored (the evaluation grid's regimes the probe never saw).
HELD_OUT = ("interpolate", "extrapolate")
_VERSION = 1  # of the dataset's recipe: a change of it invalidates the cache


@dataclass(frozen=True)
class EncoderDataSpec:
    """What :func:`encoder_dataset` collects (the cache key).

    The task, the runs' ``action_repeat`` and episode length (``max_steps``), ``fit_contexts`` training-range
    contexts to fit the probe on (the first of the ``double`` set, context seed 0: the study runs' own), one
    episode each, ``heldout_episodes`` per held-out grid context, and the ``seed`` of the actions and the env.
    """

    task: str = "ball_in_cup-catch"
    action_repeat: int = 2
    max_steps: int = 500
    fit_contexts: int = 40
    heldout_episodes: int = 2
    seed: int = 0

    def __post_init__(self):
        for name in ("action_repeat", "max_steps", "fit_contexts", "heldout_episodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.fit_contexts < 4:
            raise ValueError(
                f"fit_contexts must be at least 4 (a probe fit on fewer extrapolates wildly), got {self.fit_contexts}"
            )
        feature_names(self.task)  # an unknown task fails here, before any episode

    @classmethod
    def of_run(cls, config, **overrides) -> EncoderDataSpec:
        """The spec matching a run's control rate and episode length (``overrides``: any field, e.g. ``max_steps``
        to score runs trained on other episode lengths on the same data)."""
        fields = {"task": config.task, "action_repeat": config.action_repeat, "max_steps": config.episode_length}
        return cls(**{**fields, **overrides})

    def key(self) -> str:
        text = json.dumps({**asdict(self), "version": _VERSION}, sort_keys=True)
        return f"{self.task}_{hashlib.sha256(text.encode()).hexdigest()[:12]}"


def _cache_dir(cache_dir) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    root = os.environ.get("TORCHRL_DALI_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "torchrl_dali"
    )
    return Path(root) / "encoder_data"


def _split_contexts(spec: EncoderDataSpec) -> dict[str, ContextSet]:
    grid = ContextSet.evaluation_grid(spec.task)
    fit = ContextSet.from_name(spec.task, "double", num_contexts=max(100, spec.fit_contexts), seed=0)
    out = {"fit": ContextSet(spec.task, list(fit)[: spec.fit_contexts])}
    for name in HELD_OUT:
        out[name] = ContextSet(spec.task, [c for c, r in zip(grid, grid.regimes, strict=True) if r == name])
    return out


def encoder_dataset(spec: EncoderDataSpec | None = None, *, cache_dir=None) -> dict[str, TensorDict]:
    """The instrument's fixed dataset: ``{"fit", "interpolate", "extrapolate"}`` -> ``[E, T]`` random-action
    episodes, built once per :class:`EncoderDataSpec` and cached (atomically) under ``cache_dir`` (default:
    ``$TORCHRL_DALI_CACHE`` or ``~/.cache/torchrl_dali``, then ``encoder_data/``).
    """
    spec = spec or EncoderDataSpec()
    path = _cache_dir(cache_dir) / f"{spec.key()}.pt"
    if path.exists():
        stored = torch.load(path, weights_only=True)
        return {name: TensorDict.from_dict(value, batch_dims=2) for name, value in stored.items()}
    data = {}
    for offset, (name, contexts) in enumerate(_split_contexts(spec).items()):
        data[name] = collect_random_episodes(
            spec.task,
            contexts,
            episodes_per_context=1 if name == "fit" else spec.heldout_episodes,
            max_steps=spec.max_steps,
            seed=spec.seed + offset,
            action_repeat=spec.action_repeat,
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.partial")
    torch.save({name: td.to_dict() for name, td in data.items()}, partial)
    os.replace(partial, path)
    return data


def _rows(context_source, episodes: TensorDict) -> FDRows:
    return forward_dynamics_rows(
        context_source,
        episodes["observation"].float(),
        episodes["action"].float(),
        episodes["is_init"],
        episodes["next", "observation"].float(),
    )


def _targets(task: str | None, episodes: TensorDict) -> torch.Tensor:
    value = episodes["context_value"][:, 0].float()  # [E, F]
    return (value if task is None else normalize_context(task, value)).double()


def encoder_scores(
    context_source,
    forward_model,
    data: Mapping[str, TensorDict],
    task: str | None,
    *,
    names: Sequence[str] | None = None,
    l2: float = 1e-3,
) -> list[dict]:
    """The probe, swap and spread scores of one context group on :func:`encoder_dataset`'s episodes.

    ``context_source`` is an :class:`~torchrl_dali.modules.context_source.InferredContext`, ``task`` names and
    normalises the factors (``None``: the episodes' ``context_value`` as it is, factors named by ``names``).
    Returns rows ``{"split", "metric", "factor", "value"}``: ``r2_episode`` / ``r2_window`` per factor (and
    ``"mean"``), then (factor ``""``) ``swap_ratio``, ``zero_ratio``, ``fd_own_step``, ``fd_own_mean``,
    ``fd_other``, ``fd_zero``, ``spread_within``, ``spread_between``, ``spread_between_within``.
    """
    if task is not None:
        names = feature_names(task)
    elif names is None:
        raise ValueError("encoder_scores needs a task or the factor names")
    fit = _rows(context_source, data["fit"])
    fit_y = _targets(task, data["fit"])
    x = fit.context[fit.valid].double()
    y = fit_y[:, None, :].expand(*fit.valid.shape, -1)[fit.valid]
    probe = ridge_probe(x, y, l2=l2)
    out = []
    for split in HELD_OUT:
        rows, targets = _rows(context_source, data[split]), _targets(task, data[split])
        weight = rows.valid.unsqueeze(-1).double()
        means = (rows.context.double() * weight).sum(1) / weight.sum(1).clamp_min(1.0)
        per_episode = r2_score(probe(means), targets)
        window_y = targets[:, None, :].expand(*rows.valid.shape, -1)[rows.valid]
        per_window = r2_score(probe(rows.context[rows.valid].double()), window_y)
        for metric, r2 in (("r2_episode", per_episode), ("r2_window", per_window)):
            for name, value in zip(names, r2.tolist(), strict=True):
                out.append({"split": split, "metric": metric, "factor": name, "value": value})
            out.append({"split": split, "metric": metric, "factor": "mean", "value": float(r2.mean())})
        swap = context_swap_test(forward_model, rows, targets)
        for key in ("swap_ratio", "zero_ratio"):
            out.append({"split": split, "metric": key, "factor": "", "value": swap[key]})
        for key in ("own_step", "own_mean", "other", "zero"):
            out.append({"split": split, "metric": f"fd_{key}", "factor": "", "value": swap[key]})
        for key, value in context_spread(rows).items():
            out.append({"split": split, "metric": f"spread_{key}", "factor": "", "value": value})
    return out


def analyse_encoder(run, data: Mapping[str, TensorDict] | None = None, *, cache_dir=None, spec=None) -> list[dict]:
    """:func:`encoder_scores` of a loaded run's trained context group and of its initial one.

    Args:
        run: a :class:`~torchrl_dali.evaluation.rollouts.runs.LoadedRun` of a featurized DALI variant.
        data: the episodes (default: :func:`encoder_dataset` of ``spec``, cached under ``cache_dir``).
        spec: the dataset (default: :meth:`EncoderDataSpec.of_run`).

    Returns:
        :func:`encoder_scores`' rows with a ``weights`` column, ``"trained"`` or ``"initial"``.

    Examples:
        >>> import tempfile
        >>> from torchrl_dali.evaluation import analyse_encoder, load_run
        >>> from torchrl_dali.evaluation.analysis.encoder_instrument import EncoderDataSpec, encoder_dataset
        >>> from torchrl_dali.testing import trained_run
        >>> spec = EncoderDataSpec("ball_in_cup-catch", max_steps=40, fit_contexts=4, heldout_episodes=1)
        >>> rows = analyse_encoder(load_run(trained_run()), encoder_dataset(spec, cache_dir=tempfile.mkdtemp()))
        >>> sorted({row["weights"] for row in rows}), sorted(rows[0])
        (['initial', 'trained'], ['factor', 'metric', 'split', 'value', 'weights'])
    """
    if run.agent.forward_model is None or not hasattr(run.agent.context, "encoder"):
        raise ValueError(
            f"the encoder instrument measures a context encoder, and variant {run.variant!r} has none: "
            f"run it on a DALI variant"
        )
    if run.modality != "featurized":
        raise ValueError(
            f"the encoder instrument reads featurized observations; run {run.label!r} is {run.modality!r} "
            f"(its tokens are CNN embeddings of pixels, which the instrument's dataset does not render)"
        )
    initial_context, initial_forward = initial_context_group(run)  # before any episode: its errors first
    if data is None:
        data = encoder_dataset(spec or EncoderDataSpec.of_run(run.config), cache_dir=cache_dir)
    device = run.agent.device
    data = {name: td.to(device) for name, td in data.items()}
    rows = []
    groups = (("trained", run.agent.context, run.agent.forward_model), ("initial", initial_context, initial_forward))
    for weights, context, forward_model in groups:
        was_training = context.training
        context.eval()
        try:
            rows += [{"weights": weights, **row} for row in encoder_scores(context, forward_model, data, run.task)]
        finally:
            context.train(was_training)
    return rows
