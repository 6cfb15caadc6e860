"""Counterfactual analysis of the context embedding (paper §5.3 and Appendix E).

For each dimension ``j`` of ``ĉ``, imagine from the same start states under ``ĉ`` and ``ĉ + Δ_j e_j`` and train
the paper's ensemble classifier to tell them apart: the cross-validated AUC ranks the dimensions, a bootstrap
gives its CI and permutation tests the gaps (docs/evaluation.md). Every count is an argument; the defaults are
the paper's.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchrl_dali._constants import DECODER_CONTEXTS, SIGNS
from torchrl_dali._optional import require

__all__ = [
    "CounterfactualProtocol",
    "CounterfactualReport",
    "perturbation_scales",
    "counterfactual_signs",
    "imagine_pair",
    "make_classifier",
    "cross_validated_probabilities",
    "roc_auc",
    "bootstrap_auc",
    "auc_permutation_test",
    "rank_dimensions",
    "plot_auc",
    "plot_trajectories",
    "plot_frame_strip",
    "world_model_imagination",
]

ImagineFn = Callable[[Any, Tensor], Tensor]


@dataclass
class CounterfactualProtocol:
    """What the analysis needs from a model: ``imagine(start, context) -> [N, H, *obs]``, the decoded imagination
    from the ``N`` start states under ``context`` (``[N, d]``, or ``[N, H, d]`` per step), with the same random
    numbers and actions on every call; the ``start`` states; their inferred ``ĉ``, ``context`` ``[N, d]``."""

    imagine: ImagineFn
    start: Any
    context: Tensor

    def __post_init__(self):
        if not callable(self.imagine):
            raise TypeError(f"imagine must be callable, got {type(self.imagine).__name__}")
        self.context = torch.as_tensor(self.context)
        if self.context.dim() != 2 or len(self.context) < 2:
            raise ValueError(f"context must be [N >= 2, d], got shape {tuple(self.context.shape)}")

    @property
    def num_dims(self) -> int:
        return self.context.shape[1]


def perturbation_scales(context: Tensor, multiple: float = 1.0) -> Tensor:
    """``Δ_j = multiple * σ(ĉ_j)`` over the dataset (population standard deviation), ``[d]``."""
    return multiple * torch.as_tensor(context).double().std(0, unbiased=False)


def counterfactual_signs(horizon: int, dim: int, seed: int = 0) -> Tensor:
    """The random signs ``[H]`` (``±1`` per imagined step, shared by all start states) of ``dim``, seeded by
    ``(seed, dim)``.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    return torch.from_numpy(np.random.default_rng([seed, dim]).choice([-1.0, 1.0], size=horizon))


@torch.no_grad()
def imagine_pair(
    protocol: CounterfactualProtocol, dim: int, delta: float, original: Tensor | None = None, signs=None
) -> tuple[Tensor, Tensor]:
    """The original trajectories and those with ``ĉ_dim`` shifted by ``delta`` (``signs[τ] * delta`` at step
    ``τ`` with ``signs`` ``[H]``), both ``[N, H, *obs]``."""
    if not 0 <= dim < protocol.num_dims:
        raise ValueError(f"dim must be in [0, {protocol.num_dims}), got {dim}")
    context = protocol.context
    if original is None:
        original = protocol.imagine(protocol.start, context)
    if signs is None:
        shifted = context.clone()
        shifted[:, dim] += torch.as_tensor(delta, dtype=shifted.dtype)
    else:
        signs = torch.as_tensor(signs, dtype=context.dtype)
        if signs.dim() != 1:
            raise ValueError(f"signs must be [H], got shape {tuple(signs.shape)}")
        shifted = context[:, None, :].repeat(1, len(signs), 1)
        shifted[:, :, dim] += delta * signs
    original, counterfactual = torch.as_tensor(original), torch.as_tensor(protocol.imagine(protocol.start, shifted))
    if original.shape != counterfactual.shape or original.dim() < 3 or len(original) != len(context):
        raise ValueError(
            f"imagine must return [N={len(context)}, H, *obs] for both contexts, got {tuple(original.shape)} and "
            f"{tuple(counterfactual.shape)}"
        )
    return original, counterfactual


def make_classifier(
    seed: int = 0,
    *,
    svm: bool = True,
    mlp: bool = True,
    adaboost: bool = True,
    adaboost_estimators: int = 50,
):
    """The paper's ensemble: standardise, then SVM (RBF, Platt-scaled) + MLP + AdaBoost, soft voting.

    AdaBoost scores the class prior, not an error, where no weak learner beats chance.
    """
    ensemble, calibration = require("sklearn.ensemble"), require("sklearn.calibration")
    svm_mod, nn_mod = require("sklearn.svm"), require("sklearn.neural_network")
    pipeline, preprocessing = require("sklearn.pipeline"), require("sklearn.preprocessing")
    members = []
    if svm:  # Platt-scaled probabilities (what SVC(probability=True), deprecated in scikit-learn 1.9, computes)
        members.append(("svm", calibration.CalibratedClassifierCV(svm_mod.SVC(random_state=seed), ensemble=False)))
    if mlp:
        members.append(("mlp", nn_mod.MLPClassifier((64,), max_iter=300, random_state=seed)))
    if adaboost:
        from torchrl_dali.evaluation.analysis._adaboost import ChanceAdaBoostClassifier

        members.append(("adaboost", ChanceAdaBoostClassifier(n_estimators=adaboost_estimators, random_state=seed)))
    if not members:
        raise ValueError("the ensemble needs at least one of svm, mlp, adaboost")
    return pipeline.make_pipeline(preprocessing.StandardScaler(), ensemble.VotingClassifier(members, voting="soft"))


def cross_validated_probabilities(x, y, *, folds: int = 5, seed: int = 0, classifier=None, groups=None) -> np.ndarray:
    """Out-of-fold ``P(label = 1)`` of every sample from stratified ``folds``-fold cross-validation.

    ``groups`` (e.g. each trajectory's start state) keeps each group in one fold: split across folds, the
    classifier memorises the training twin's label and scores the test twin *wrong*.
    """
    model_selection, exceptions = require("sklearn.model_selection"), require("sklearn.exceptions")
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y)
    classifier = make_classifier(seed) if classifier is None else classifier
    kfold = model_selection.StratifiedKFold if groups is None else model_selection.StratifiedGroupKFold
    cv = kfold(n_splits=folds, shuffle=True, random_state=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", exceptions.ConvergenceWarning)
        proba = model_selection.cross_val_predict(classifier, x, y, cv=cv, method="predict_proba", groups=groups)
    return proba[:, 1]


def _ranks(scores: np.ndarray) -> np.ndarray:
    return require("scipy.stats").rankdata(scores, axis=-1)


def roc_auc(y, scores) -> np.ndarray | float:
    """Area under the ROC curve (Mann-Whitney; ties count half); ``scores`` may be ``[..., M]`` (batched)."""
    y = np.asarray(y).astype(bool)
    scores = np.asarray(scores, dtype=np.float64)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        raise ValueError("the AUC needs samples of both labels")
    auc = (_ranks(scores)[..., y].sum(-1) - n1 * (n1 + 1) / 2) / (n1 * n0)
    return float(auc) if np.ndim(auc) == 0 else auc


def bootstrap_auc(
    y, scores, *, resamples: int = 500, confidence: float = 0.95, seed: int = 0, groups=None
) -> tuple[float, float]:
    """Percentile CI of the AUC from a bootstrap that keeps both classes' sizes: each label's samples resampled
    apart, or with ``groups`` (each holding the same labels, e.g. an original and its counterfactual) whole
    groups."""
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    y = np.asarray(y).astype(bool)
    scores = np.asarray(scores, dtype=np.float64)
    rng = np.random.default_rng(seed)
    if groups is None:
        pos, neg = np.flatnonzero(y), np.flatnonzero(~y)
        index = np.concatenate([rng.choice(pos, (resamples, len(pos))), rng.choice(neg, (resamples, len(neg)))], 1)
        labels = np.concatenate([np.ones(len(pos), bool), np.zeros(len(neg), bool)])
    else:
        groups = np.asarray(groups)
        order = np.lexsort((y, groups))  # by group, then label
        _, sizes = np.unique(groups, return_counts=True)
        if len(set(sizes.tolist())) != 1:
            raise ValueError("bootstrap groups must all have the same size")
        members = order.reshape(len(sizes), sizes[0])  # [G, m]
        pattern = y[members]
        if not (pattern == pattern[:1]).all():
            raise ValueError("bootstrap groups must all hold the same labels (e.g. one original, one counterfactual)")
        picked = rng.integers(0, len(members), (resamples, len(members)))
        index = members[picked].reshape(resamples, -1)
        labels = np.tile(pattern[0], len(members))
    aucs = roc_auc(labels, scores[index])
    alpha = (1 - confidence) / 2
    low, high = np.quantile(aucs, [alpha, 1 - alpha])
    return float(low), float(high)


def auc_permutation_test(y, scores_a, scores_b, *, iterations: int = 1000, seed: int = 0) -> tuple[float, float]:
    """Paired two-sided permutation test of ``AUC_a - AUC_b`` on the same samples: each permutation swaps a
    sample's two ranks with probability 1/2; returns the gap and ``(1 + #{|null gap| >= |gap|}) / (1 + iterations)``.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    y = np.asarray(y).astype(bool)
    a, b = _ranks(np.asarray(scores_a, dtype=np.float64)), _ranks(np.asarray(scores_b, dtype=np.float64))
    if a.shape != b.shape or a.shape != y.shape:
        raise ValueError(f"scores and labels must have the same shape, got {a.shape}, {b.shape}, {y.shape}")
    observed = roc_auc(y, a) - roc_auc(y, b)
    swap = np.random.default_rng(seed).random((iterations, len(y))) < 0.5
    null = roc_auc(y, np.where(swap, b, a)) - roc_auc(y, np.where(swap, a, b))
    p_value = (1 + np.sum(np.abs(null) >= abs(observed) - 1e-12)) / (1 + iterations)
    return float(observed), float(p_value)


@dataclass
class CounterfactualReport:
    """What :func:`rank_dimensions` measured: ``table`` (``multiple, sign, dim, delta, auc, ci_low, ci_high,
    rank``, rank 1 the highest AUC), ``tests`` (``multiple, dim_a, dim_b, auc_gap, p_value``), the out-of-fold
    ``probabilities`` ``[2N]`` per ``(multiple, dim)`` and their ``labels`` (first N: originals, 0)."""

    table: object
    tests: object
    probabilities: dict[tuple[float, int], np.ndarray] = field(default_factory=dict)
    labels: np.ndarray | None = None

    def ranking(self, multiple: float | None = None) -> list[int]:
        """The dimensions by decreasing AUC (for ``multiple``, default: the first one)."""
        t = self.table
        multiple = t["multiple"].iloc[0] if multiple is None else multiple
        return t[t["multiple"] == multiple].sort_values("rank")["dim"].astype(int).tolist()


def _flatten(trajectories: Tensor) -> np.ndarray:
    return trajectories.detach().double().reshape(len(trajectories), -1).cpu().numpy()


def rank_dimensions(
    protocol: CounterfactualProtocol,
    *,
    dims: Iterable[int] | None = None,
    multiples: Sequence[float] = (1.0,),
    folds: int = 5,
    bootstrap: int = 500,
    permutations: int = 1000,
    top: int = 3,
    confidence: float = 0.95,
    seed: int = 0,
    classifier: Callable[[], Any] | None = None,
    featurize: Callable[[Tensor], Tensor] | None = None,
    sign: str = "constant",
) -> CounterfactualReport:
    """Ranks the dimensions of ``ĉ`` by how detectable their perturbation is in imagination.

    Args:
        protocol: the imagination function, start states and their ``ĉ``.
        dims: the dimensions to test (default: all).
        multiples: ``Δ_j = multiple * σ(ĉ_j)``; the analysis runs once per multiple.
        folds, bootstrap, permutations: cross-validation folds, AUC CI resamples, permutation-test iterations
            (paper: 5, 500, 1000); permutation tests between every pair of the ``top`` best dimensions.
        confidence, seed: CI coverage; the seed of folds, classifiers, bootstrap, permutations and signs.
        classifier: a factory of fresh scikit-learn classifiers (default: :func:`make_classifier` ``(seed)``).
        featurize: trajectories ``[N, H, *obs]`` -> classifier inputs (default: flatten).
        sign: ``"constant"`` (``+Δ_j``, the paper) or ``"random"`` (``±Δ_j`` per step, the authors' code).

    Examples:
        >>> def imagine(start, c):  # dimension 0 sets the slope of a line, dimension 1 does nothing
        ...     return (start[:, None, None] + c[:, :1, None] * torch.arange(8.0)[None, :, None]).float()
        >>> g = torch.Generator().manual_seed(0)
        >>> protocol = CounterfactualProtocol(imagine, torch.randn(40, generator=g), torch.randn(40, 2, generator=g))
        >>> report = rank_dimensions(protocol, multiples=(3.0,), folds=3, bootstrap=50, permutations=50, top=2,
        ...                          classifier=lambda: make_classifier(0, svm=False, mlp=False))
        >>> report.ranking(), bool(report.table.set_index("dim").loc[0, "auc"] > 0.9)
        ([0, 1], True)
    """
    pd = require("pandas")
    dims = list(range(protocol.num_dims)) if dims is None else [int(d) for d in dims]
    if not dims:
        raise ValueError("dims must not be empty")
    bad = [d for d in dims if not 0 <= d < protocol.num_dims]
    if bad:
        raise ValueError(f"dims {bad} are out of range for a {protocol.num_dims}-d context")
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    if not multiples:
        raise ValueError("multiples must not be empty")
    if sign not in SIGNS:
        raise ValueError(f"sign must be one of {list(SIGNS)}, got {sign!r}")
    featurize = featurize or (lambda t: t)
    with torch.no_grad():
        original = torch.as_tensor(protocol.imagine(protocol.start, protocol.context))
    if original.dim() < 3:
        raise ValueError(f"imagine must return [N, H, *obs], got shape {tuple(original.shape)}")
    n = len(protocol.context)
    labels = np.concatenate([np.zeros(n, dtype=np.int64), np.ones(n, dtype=np.int64)])
    groups = np.concatenate([np.arange(n), np.arange(n)])  # a trajectory and its counterfactual share a fold
    x_original = _flatten(featurize(original))
    rows, tests, probabilities = [], [], {}
    for multiple in multiples:
        scales = perturbation_scales(protocol.context, multiple)
        aucs = {}
        for dim in dims:
            delta = float(scales[dim])
            signs = counterfactual_signs(original.shape[1], dim, seed) if sign == "random" else None
            _, counterfactual = imagine_pair(protocol, dim, delta, original=original, signs=signs)
            x = np.concatenate([x_original, _flatten(featurize(counterfactual))])
            clf = classifier() if classifier is not None else make_classifier(seed)
            p = cross_validated_probabilities(x, labels, folds=folds, seed=seed, classifier=clf, groups=groups)
            probabilities[(multiple, dim)] = p
            aucs[dim] = roc_auc(labels, p)
            low, high = bootstrap_auc(
                labels, p, resamples=bootstrap, confidence=confidence, seed=seed + dim, groups=groups
            )
            rows.append(
                dict(multiple=multiple, sign=sign, dim=dim, delta=delta, auc=aucs[dim], ci_low=low, ci_high=high)
            )
        order = sorted(dims, key=lambda d: (-aucs[d], d))
        for row in rows[-len(dims) :]:
            row["rank"] = order.index(row["dim"]) + 1
        best = order[: max(2, top)]
        for i, a in enumerate(best):
            for b in best[i + 1 :]:
                pa, pb = probabilities[(multiple, a)], probabilities[(multiple, b)]
                gap, p_value = auc_permutation_test(labels, pa, pb, iterations=permutations, seed=seed)
                tests.append(dict(multiple=multiple, dim_a=a, dim_b=b, auc_gap=gap, p_value=p_value))
    columns = ["multiple", "dim_a", "dim_b", "auc_gap", "p_value"]
    return CounterfactualReport(pd.DataFrame(rows), pd.DataFrame(tests, columns=columns), probabilities, labels)


def plot_auc(
    report: CounterfactualReport,
    path: str | os.PathLike,
    *,
    multiple: float | None = None,
    names: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """AUC ± CI per dimension (the paper's Figure 6), the chance level 0.5 dashed, sorted by dimension."""
    from torchrl_dali.evaluation.analysis.plots import new_figure, save_figure

    t = report.table
    multiple = t["multiple"].iloc[0] if multiple is None else multiple
    t = t[t["multiple"] == multiple].sort_values("dim")
    if t.empty:
        raise ValueError(f"the report has no rows for multiple {multiple}")
    labels = list(names) if names is not None else [f"ĉ{int(d)}" for d in t["dim"]]
    fig, axes = new_figure(1, 1, figsize=(0.6 * len(t) + 2.5, 3.2))
    ax = axes[0, 0]
    err = np.stack([t["auc"] - t["ci_low"], t["ci_high"] - t["auc"]]).clip(min=0)
    best = int(t.loc[t["rank"].idxmin(), "dim"])
    colors = ["#D55E00" if int(d) == best else "#0072B2" for d in t["dim"]]
    ax.bar(range(len(t)), t["auc"], yerr=err, color=colors, capsize=3)
    ax.axhline(0.5, color="grey", linestyle="--", linewidth=1)
    ax.set_xticks(range(len(t)))
    ax.set_xticklabels(labels)
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel("AUC (95% CI)")
    ax.set_title(title or f"counterfactual detectability, Δ = {multiple:g} σ")
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def plot_trajectories(
    original,
    counterfactual,
    path: str | os.PathLike,
    *,
    variables: Sequence[int],
    names: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Decoded state variables (indices ``variables`` of ``[H, D]`` trajectories) over the horizon, original vs
    counterfactual, one panel each."""
    from torchrl_dali.evaluation.analysis.plots import new_figure, save_figure

    original, counterfactual = np.asarray(original, dtype=float), np.asarray(counterfactual, dtype=float)
    if original.shape != counterfactual.shape or original.ndim != 2:
        raise ValueError(f"expected two [H, D] trajectories, got {original.shape} and {counterfactual.shape}")
    variables = list(variables)
    bad = [v for v in variables if not 0 <= v < original.shape[1]]
    if bad or not variables:
        raise ValueError(f"variables must be indices in [0, {original.shape[1]}), got {variables}")
    names = list(names) if names is not None else [f"o[{v}]" for v in variables]
    fig, axes = new_figure(1, len(variables), figsize=(3.6 * len(variables), 3.0))
    for ax, v, name in zip(axes[0], variables, names, strict=True):
        ax.plot(original[:, v], color="#0072B2", label="original")
        ax.plot(counterfactual[:, v], color="#E69F00", label="counterfactual")
        ax.set_xlabel("imagined step")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(frameon=False, fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def _as_images(frames) -> np.ndarray:
    frames = np.asarray(frames, dtype=float)
    if frames.ndim != 4:
        raise ValueError(f"expected frames [H, C, h, w] or [H, h, w, C], got shape {frames.shape}")
    if frames.shape[1] in (1, 3) and frames.shape[-1] not in (1, 3):
        frames = frames.transpose(0, 2, 3, 1)
    if frames.max() > 1.5:  # 0-255 images
        frames = frames / 255.0
    return frames.clip(0.0, 1.0)


def plot_frame_strip(
    original, counterfactual, path: str | os.PathLike, *, every: int = 5, title: str | None = None
) -> Path:
    """Rows original, counterfactual and ``|difference|`` of imagined frames (``[H, C, h, w]`` or
    ``[H, h, w, C]``, in ``[0, 1]`` or 0-255) every ``every`` steps (paper: 5)."""
    from torchrl_dali.evaluation.analysis.plots import new_figure, save_figure

    a, b = _as_images(original), _as_images(counterfactual)
    if a.shape != b.shape:
        raise ValueError(f"original and counterfactual frames differ in shape: {a.shape} vs {b.shape}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    steps = list(range(0, len(a), every))
    diff = np.abs(a - b)
    diff = diff / max(float(diff.max()), 1e-12)
    fig, axes = new_figure(3, len(steps), figsize=(0.9 * len(steps) + 0.8, 3.1))
    for row, (images, label) in enumerate(((a, "original"), (b, "counterfactual"), (diff, "|difference|"))):
        for col, t in enumerate(steps):
            ax = axes[row, col]
            image = images[t]
            ax.imshow(image[..., 0] if image.shape[-1] == 1 else image, cmap="gray" if image.shape[-1] == 1 else None)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 2:
                ax.set_xlabel(str(t), fontsize=7)
        axes[row, 0].set_ylabel(label, fontsize=7)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def _one_hot_mode(logits: Tensor) -> Tensor:
    mode = torch.nn.functional.one_hot(logits.argmax(-1), logits.shape[-1]).to(logits.dtype)
    return mode.reshape(*logits.shape[:-2], -1)


def world_model_imagination(
    world_model,
    *,
    horizon: int = 64,
    actor=None,
    recorded_actions: bool = False,
    latent: str = "sample",
    seed: int | None = 0,
    decoder_context: str = "shifted",
) -> ImagineFn:
    """The imagination function of a :class:`~torchrl_dali.modules.world_model.ContextWorldModel`.

    ``imagine(start, context)`` takes start states (a mapping with ``"belief"`` ``h_t`` ``[N, deter]`` and the
    real observation ``o_t`` under the model's ``obs_key``) and ``ĉ`` (``[N, d]``, or ``[N, H, d]`` per step)
    and returns the decoded ``ô_t ... ô_{t+H-1}`` ``[N, H, *obs]``:

    - ``z_t ~ q(z | h_t, e(o_t)[, ĉ_t])`` (shallow integration: where ``ĉ`` acts);
    - ``H - 1`` prior steps with zero actions (the paper's Ball-in-Cup setting), the ``actor``'s deterministic
      actions (Walker) or, with ``recorded_actions``, the episode's own (``start["action"]`` ``[N, >= H - 1, a]``,
      the authors' code);
    - ``ô_τ = decoder(z_τ, h_τ[, ĉ_τ])`` (symexp for featurized observations). A deep decoder reads ``ĉ``:
      ``decoder_context="original"`` gives it the start state's own ``start["context"]`` at every step, so a
      shift acts through the imagined dynamics only.

    Latents are sampled with the same random numbers on every call (``seed``; ``None``: the global generator),
    or ``latent="mode"`` takes the most likely class. The model runs in eval mode, without gradients.

    Examples:
        >>> from torchrl_dali.modules.world_model import ContextWorldModel
        >>> wm = ContextWorldModel((5,), 2, size="tiny", integration="shallow", context_dim=3)
        >>> imagine = world_model_imagination(wm, horizon=6)
        >>> start = {"belief": torch.zeros(4, wm.size.deter), "observation": torch.randn(4, 5)}
        >>> c = torch.randn(4, 3)
        >>> out = imagine(start, c)
        >>> out.shape, bool(torch.equal(out, imagine(start, c)))  # the same random numbers on every call
        (torch.Size([4, 6, 5]), True)
    """
    if latent not in ("sample", "mode"):
        raise ValueError(f"latent must be 'sample' or 'mode', got {latent!r}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if recorded_actions and actor is not None:
        raise ValueError("recorded_actions takes the episode's actions: pass actor=None")
    if decoder_context not in DECODER_CONTEXTS:
        raise ValueError(f"decoder_context must be one of {list(DECODER_CONTEXTS)}, got {decoder_context!r}")
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives import symexp

    wm = world_model

    def decode(state, belief, context):
        out = wm.nets.decoder(*wm.head_inputs(state, belief, context))
        return out if wm.pixels else symexp(out)

    def act(state, belief, context, recorded, step):
        if recorded is not None:
            return recorded[:, step]
        if actor is None:
            return state.new_zeros(*state.shape[:-1], wm.action_dim)
        td = TensorDict({"state": state, "belief": belief}, state.shape[:-1])
        if wm.deep:
            td.set(wm.context_key, context)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(td).get("action")

    @torch.no_grad()
    def imagine(start, context: Tensor) -> Tensor:
        belief = start["belief"]
        recorded = _recorded_actions(start, horizon, wm.action_dim).to(belief) if recorded_actions else None
        steps = [None] * horizon
        if wm.integration != "none":
            context = context.to(belief.device, torch.float32)
            if context.dim() == 3 and context.shape[1] != horizon:
                raise ValueError(f"a per-step context must be [N, H={horizon}, d], got {tuple(context.shape)}")
            steps = [context[:, tau] for tau in range(horizon)] if context.dim() == 3 else [context] * horizon
        decoded = steps
        if decoder_context == "original" and wm.deep:
            try:
                own = start["context"]
            except KeyError:
                message = 'decoder_context="original" needs "context" [N, d] in the start states (their own ĉ)'
                raise KeyError(message) from None
            decoded = [own.to(belief.device, torch.float32)] * horizon
        training = wm.training
        wm.eval()
        try:
            devices = [belief.device] if belief.device.type == "cuda" else []
            with torch.random.fork_rng(devices=devices, enabled=seed is not None):
                if seed is not None:
                    torch.manual_seed(seed)
                logits, state = wm.nets.posterior(belief, wm.posterior_input(wm.embed(start[wm.obs_key]), steps[0]))
                state = _one_hot_mode(logits) if latent == "mode" else state
                frames = [decode(state, belief, decoded[0])]
                for tau in range(horizon - 1):
                    action = act(state, belief, steps[tau], recorded, tau)
                    logits, state, belief = wm.transition(state, belief, action, steps[tau + 1])
                    state = _one_hot_mode(logits) if latent == "mode" else state
                    frames.append(decode(state, belief, decoded[tau + 1]))
        finally:
            wm.train(training)
        return torch.stack(frames, 1)

    return imagine


def _recorded_actions(start, horizon: int, action_dim: int) -> Tensor:
    try:
        actions = start["action"]
    except KeyError:
        raise KeyError('recorded_actions needs "action" [N, H - 1, action_dim] in the start states') from None
    if actions.dim() != 3 or actions.shape[1] < horizon - 1 or actions.shape[2] != action_dim:
        raise ValueError(
            f'start["action"] must be [N, >= {horizon - 1}, {action_dim}] for horizon {horizon}, '
            f"got {tuple(actions.shape)}"
        )
    return actions
