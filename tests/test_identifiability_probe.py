"""The identifiability probe on collected features: planted signal, noise, per-factor, per-step and per-K reports."""

import numpy as np
import pytest
import torch

pd = pytest.importorskip("pandas")

from torchrl_dali.envs import ContextSet, normalize_context  # noqa: E402
from torchrl_dali.evaluation.analysis.identifiability import plot_probe, probe_context  # noqa: E402
from torchrl_dali.linear_probe import ridge_probe  # noqa: E402

TASK = "ball_in_cup-catch"
STEPS = 12


def dataset(seed=0, steps=STEPS):
    """Episodes under 20 training contexts and the evaluation grid's contexts, `steps` rows per episode."""
    train = ContextSet.from_name(TASK, "double", num_contexts=20, seed=seed)
    grid = ContextSet.evaluation_grid(TASK)
    raw = torch.cat([train.as_tensor(), grid.as_tensor()]).double()
    regimes = list(train.regimes) + list(grid.regimes)
    e = len(raw)
    contexts = raw.repeat_interleave(steps, 0)
    return dict(
        contexts=contexts,
        episode=torch.arange(e).repeat_interleave(steps),
        step=torch.arange(steps).repeat(e),
        regime=[r for r in regimes for _ in range(steps)],
    )


def planted(data, factors=(0, 1), noise=0.01, dim=6, seed=0, scale_by_step=False):
    g = torch.Generator().manual_seed(seed)
    target = normalize_context(TASK, data["contexts"])[:, list(factors)]
    mix = torch.randn(len(factors), dim, generator=g, dtype=torch.float64)
    noise = noise * torch.ones(len(target), 1, dtype=torch.float64)
    if scale_by_step:  # the context becomes readable as the episode goes on: the noise shrinks with the step
        noise = noise * 4 * (STEPS - data["step"].double()[:, None]) / STEPS
    return target @ mix + noise * torch.randn(len(target), dim, generator=g, dtype=torch.float64)


def test_a_planted_linear_signal_gives_r2_near_one_everywhere():
    data = dataset()
    report = probe_context(planted(data), task=TASK, **data)
    s = report.scores
    assert set(s["split"]) == {"fit", "interpolate", "extrapolate", "mixed"}
    assert set(s["factor"]) == {"gravity", "string_length", "mean"}
    assert (s["r2"] > 0.99).all(), s[s["r2"] <= 0.99]
    assert report.r2("extrapolate", level="episode", factor="gravity") > 0.999
    # the held-out interpolate contexts are not among those fit on
    fit = {tuple(c) for c in report.fit_contexts.tolist()}
    assert fit and not fit & {tuple(c) for c in report.heldout_contexts.tolist()}


def test_pure_noise_gives_r2_at_most_about_zero():
    data = dataset()
    noise = torch.randn(len(data["contexts"]), 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    s = probe_context(noise, task=TASK, **data).scores
    held_out = s[s["split"] != "fit"]
    assert (held_out["r2"] < 0.1).all(), held_out
    assert s[(s["split"] == "fit") & (s["level"] == "window")]["r2"].max() < 0.15  # a 6-d noise fit explains little


def test_per_factor_reporting_names_the_right_factor():
    data = dataset()
    only_gravity = torch.cat(
        [
            planted(data, factors=(0,), dim=3),
            torch.randn(len(data["step"]), 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64),
        ],
        1,
    )
    report = probe_context(only_gravity, task=TASK, **data)
    for split in ("interpolate", "extrapolate"):
        assert report.r2(split, factor="gravity") > 0.99
        assert report.r2(split, factor="string_length") < 0.1
    assert report.r2("extrapolate", factor="mean") == pytest.approx(
        (report.r2("extrapolate", factor="gravity") + report.r2("extrapolate", factor="string_length")) / 2
    )


def test_the_probe_is_the_shared_ridge_probe_fit_on_the_fit_rows():
    data = dataset()
    x = planted(data, noise=0.3)
    fit = torch.tensor([r == "interpolate" for r in data["regime"]]) & (data["episode"] < 20)
    report = probe_context(x, task=TASK, fit=fit, l2=0.1, **data)
    expected = ridge_probe(x[fit], normalize_context(TASK, data["contexts"])[fit], l2=0.1)
    torch.testing.assert_close(report.probes[0].weight, expected.weight)
    assert report.scores.query("split == 'fit' and level == 'window'")["num_samples"].iloc[0] == int(fit.sum())


def test_r2_rises_with_the_step_and_with_k():
    data = dataset()
    features = {k: planted(data, noise=noise, seed=3, scale_by_step=True) for k, noise in [(8, 1.0), (64, 0.1)]}
    report = probe_context(features, task=TASK, step_bins=[0, 3, 6, 9, 12], **data)  # larger K: less noise
    curve = report.by_step.query("window == 64 and split == 'extrapolate' and factor == 'mean'")
    assert curve["step_low"].tolist() == [0, 3, 6, 9]
    assert np.all(np.diff(curve["r2"].to_numpy()) > 0) and curve["r2"].iloc[-1] > 0.9
    assert report.r2("extrapolate", window=64) > report.r2("extrapolate", window=8)
    with pytest.raises(ValueError, match="pass window"):
        report.r2("extrapolate")


def test_bad_inputs_are_named():
    data = dataset()
    x = planted(data)
    with pytest.raises(ValueError, match=r"fit selects \['extrapolate', 'mixed'\] rows"):
        probe_context(x, task=TASK, fit=torch.ones(len(x), dtype=torch.bool), **data)
    moved = dict(data, contexts=data["contexts"].clone())
    moved["contexts"][5, 0] += 1.0
    with pytest.raises(ValueError, match="context changes within episode 0"):
        probe_context(x, task=TASK, **moved)
    with pytest.raises(ValueError, match="step has 3 entries"):
        probe_context(x, task=TASK, **dict(data, step=torch.arange(3)))
    with pytest.raises(ValueError, match=r"unknown regime labels \['train'\]"):
        probe_context(x, task=TASK, **dict(data, regime=["train"] * len(x)))
    with pytest.raises(ValueError, match="features \\(window 0\\) must be"):
        probe_context(x[:-1], task=TASK, **data)
    with pytest.raises(ValueError, match="has 2 context features"):
        probe_context(x, task=TASK, **dict(data, contexts=data["contexts"][:, :1]))


def test_probe_figure_is_a_png(tmp_path):
    from matplotlib import image

    data = dataset()
    report = probe_context({16: planted(data, noise=0.5), 64: planted(data)}, task=TASK, **data)
    path = plot_probe(report, tmp_path / "probe.png", title="planted")
    raw = path.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) > 10_000
    assert image.imread(path)[..., :3].std() > 0.01
