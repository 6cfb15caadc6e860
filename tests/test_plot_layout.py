"""The IQM figure's x tick labels stay readable: no label overlaps another, within a panel or across panels."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")
pytest.importorskip("rliable")

from torchrl_dali.evaluation import plots  # noqa: E402
from torchrl_dali.evaluation.aggregate import iqm_report  # noqa: E402
from torchrl_dali.evaluation.scores import normalize_scores, result_row, results_table  # noqa: E402
from torchrl_dali.evaluation.zero_shot import select_contexts  # noqa: E402

TASK = "ball_in_cup-catch"


def quick_table():
    """What ``evaluate --quick`` gives for one seed: 2 contexts per regime, 2 episodes, a collapsed CI."""
    contexts = select_contexts(TASK, 2, ("interpolate", "extrapolate"))
    rng = np.random.default_rng(0)
    rows = []
    for i, context in enumerate(contexts):
        common = dict(task=TASK, modality="featurized", context=context, context_index=i, seed=0)
        for episode in range(2):
            random_return = float(rng.uniform(0, 600))
            rows.append(result_row(variant="random", episode=episode, episode_return=random_return, **common))
            agent_return = float(np.clip(0.5 * random_return + rng.normal(0, 200), 0, 1000))
            rows.append(result_row(variant="dreamer-dr", episode=episode, episode_return=agent_return, **common))
    return normalize_scores(results_table(rows))


def test_iqm_tick_labels_do_not_overlap(tmp_path, monkeypatch):
    figures = []
    save = plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: figures.append(fig) or save(fig, path))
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
