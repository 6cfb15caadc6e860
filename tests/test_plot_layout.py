"""The figures stay readable: the IQM figure's x tick labels overlap no other, a collapsed interval says why,
and the probe figure's legends cover no curve."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")
pytest.importorskip("rliable")

from torchrl_dali.evaluation.analysis import plots  # noqa: E402
from torchrl_dali.evaluation.rollouts.zero_shot import select_contexts  # noqa: E402
from torchrl_dali.evaluation.statistics.aggregate import iqm_report  # noqa: E402
from torchrl_dali.evaluation.statistics.scores import normalize_scores, result_row, results_table  # noqa: E402

TASK = "ball_in_cup-catch"


def quick_table(seeds=(0,)):
    """What ``evaluate --quick`` gives: 2 contexts per regime, 2 episodes per seed; one seed: a collapsed CI."""
    contexts = select_contexts(TASK, 2, ("interpolate", "extrapolate"))
    rng = np.random.default_rng(0)
    rows = []
    for seed in seeds:
        for i, context in enumerate(contexts):
            common = dict(task=TASK, modality="featurized", context=context, context_index=i, seed=seed)
            for episode in range(2):
                random_return = float(rng.uniform(0, 600))
                rows.append(result_row(variant="random", episode=episode, episode_return=random_return, **common))
                agent_return = float(np.clip(0.5 * random_return + rng.normal(0, 200), 0, 1000))
                rows.append(result_row(variant="dreamer-dr", episode=episode, episode_return=agent_return, **common))
    return normalize_scores(results_table(rows))


def test_iqm_tick_labels_do_not_overlap(tmp_path, monkeypatch):
    figures = capture_figures(monkeypatch)
    plots.plot_iqm(iqm_report(quick_table(), reps=100), tmp_path / "iqm.png")
    (fig,) = figures
    renderer = fig.canvas.get_renderer()
    boxes = []
    for ax in fig.axes:
        low, high = ax.get_xlim()
        shown = [t for t in ax.get_xticklabels() if t.get_text() and low <= t.get_position()[0] <= high]
        assert 2 <= len(shown) <= 5, [t.get_text() for t in shown]
        boxes += [t.get_window_extent(renderer) for t in shown]
    overlapping = [(a, b) for i, a in enumerate(boxes) for b in boxes[i + 1 :] if a.overlaps(b)]
    assert not overlapping


def capture_figures(monkeypatch):
    figures = []
    save = plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: figures.append(fig) or save(fig, path))
    return figures


def probe_report():
    """An AgentProbeReport of ĉ and h on three splits, two factors, three windows: the analyse probe figure's data."""
    import pandas as pd

    from torchrl_dali.evaluation.analysis.identifiability import AgentProbeReport

    rng = np.random.default_rng(0)
    splits, factors = ("interpolate", "extrapolate", "mixed"), ("gravity", "string_length", "mean")
    scores, by_step = [], []
    for feature, windows in (("c_hat", (8, 16, 32)), ("belief", (0,))):
        for window in windows:
            for level in ("window", "episode"):
                for split in splits:
                    for factor in factors:
                        row = dict(feature=feature, window=window, level=level, split=split, factor=factor)
                        scores.append(dict(row, r2=float(rng.uniform(-0.5, 1.0))))
            for split in splits:
                for low in range(0, 500, 100):  # R² rising over the episode, as a trained encoder's does
                    r2 = float(np.clip(low / 500 + rng.normal(0, 0.1), -0.5, 1.0))
                    row = dict(feature=feature, window=window, split=split, factor="mean", r2=r2)
                    by_step.append(dict(row, step_low=low, step_high=low + 100))
    return AgentProbeReport(scores=pd.DataFrame(scores), by_step=pd.DataFrame(by_step), window=32)


def test_probe_legends_cover_no_curve_nor_label(tmp_path, monkeypatch):
    from torchrl_dali.evaluation.analysis import identifiability as agent_probe

    figures = capture_figures(monkeypatch)
    agent_probe.plot_agent_probe(probe_report(), tmp_path / "probe.png", title="run, task")
    (fig,) = figures
    renderer = fig.canvas.get_renderer()
    legends = [ax.get_legend() for ax in fig.axes]
    assert all(legend is not None for legend in legends) and len(legends) == 3
    boxes = [legend.get_window_extent(renderer) for legend in legends]
    for ax, box in zip(fig.axes, boxes):
        for other in fig.axes:  # outside every panel: it covers no bar, curve or point
            assert not box.overlaps(other.get_window_extent(renderer))
        labels = [ax.xaxis.label, *ax.get_xticklabels()]
        assert not any(box.overlaps(t.get_window_extent(renderer)) for t in labels if t.get_text())
    assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1 :])
    assert all(fig.bbox.contains(*box.min) and fig.bbox.contains(*box.max) for box in boxes)  # on the figure


@pytest.mark.parametrize("seeds", [(0,), (0, 1, 2)])
def test_a_collapsed_interval_says_so_on_the_plot(seeds, tmp_path, monkeypatch):
    figures = capture_figures(monkeypatch)
    report = iqm_report(quick_table(seeds), reps=100)
    plots.plot_iqm(report, tmp_path / "iqm.png")
    (fig,) = figures
    notes = [[t.get_text() for t in ax.texts] for ax in fig.axes]
    collapsed = bool((report["ci_high"] - report["ci_low"]).abs().max() == 0)
    assert collapsed is (len(seeds) == 1)  # one seed: the bootstrap over runs has nothing to resample
    assert notes == ([["1 seed: no interval"]] * 2 if len(seeds) == 1 else [[], []])
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:  # the note stays inside its panel and clear of the tick labels
        for text in ax.texts:
            box, panel = text.get_window_extent(renderer), ax.get_window_extent(renderer)
            assert panel.contains(*box.min) and panel.contains(*box.max)
            assert not any(box.overlaps(t.get_window_extent(renderer)) for t in ax.get_xticklabels() if t.get_text())
