"""rliable aggregates (IQM, PoI) of results tables, and the PNG figures of an evaluation."""

import re

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
rly = pytest.importorskip("rliable.library")
rly_metrics = pytest.importorskip("rliable.metrics")
pytest.importorskip("matplotlib")

from torchrl_dali.envs import ContextSet  # noqa: E402
from torchrl_dali.evaluation.analysis.plots import (  # noqa: E402
    heatmap_data,
    learning_curve_data,
    plot_heatmaps,
    plot_iqm,
    plot_learning_curves,
    plot_poi,
)
from torchrl_dali.evaluation.statistics import aggregate  # noqa: E402
from torchrl_dali.evaluation.statistics.aggregate import (  # noqa: E402
    interquartile_mean,
    iqm_report,
    poi_report,
    probability_of_improvement,
    score_matrix,
)
from torchrl_dali.evaluation.statistics.scores import normalize_scores, result_row, results_table  # noqa: E402

TASK = "ball_in_cup-catch"
GRID = ContextSet.evaluation_grid(TASK)


def synthetic_table(variants=("dreamer-dr", "dali-s"), seeds=(0, 1, 2), episodes=2, modality="featurized"):
    """Every variant on the whole grid plus random rows; dali-s is better out of range."""
    rng = np.random.default_rng(0)
    rows = []
    for i, (context, label) in enumerate(zip(GRID, GRID.regimes)):
        for e in range(episodes):
            rows.append(
                result_row(
                    variant="random",
                    seed=0,
                    task=TASK,
                    modality=modality,
                    context=context,
                    context_index=i,
                    episode=e,
                    episode_return=float(rng.uniform(0, 200)),
                )
            )
        base = {"interpolate": 900.0, "mixed": 600.0, "extrapolate": 300.0}[label]
        for v, variant in enumerate(variants):
            for seed in seeds:
                for e in range(episodes):
                    ret = base + (150.0 * v if label != "interpolate" else 0.0) + rng.normal(0, 30)
                    rows.append(
                        result_row(
                            variant=variant,
                            seed=seed,
                            task=TASK,
                            modality=modality,
                            context=context,
                            context_index=i,
                            episode=e,
                            episode_return=float(np.clip(ret, 0, 1000)),
                        )
                    )
    return normalize_scores(results_table(rows))


def small_table(cells, variant="x", regime="interpolate"):
    """cells[seed][context] -> list of episode scores."""
    rows = []
    for seed, per_context in enumerate(cells):
        for context, scores in enumerate(per_context):
            for episode, score in enumerate(scores):
                rows.append(
                    dict(
                        variant=variant,
                        seed=seed,
                        task=TASK,
                        modality="featurized",
                        regime=regime,
                        context_index=context,
                        episode=episode,
                        normalized_score=score,
                    )
                )
    return pd.DataFrame(rows)


def test_score_matrix_is_seeds_by_contexts_of_episode_means():
    cells = [[[0.1, 0.3], [0.5]], [[0.7], [0.2, 0.4, 0.9]]]
    matrix, seeds, contexts = score_matrix(
        small_table(cells), variant="x", task=TASK, modality="featurized", regime="interpolate"
    )
    assert seeds == [0, 1] and contexts == [0, 1]
    np.testing.assert_allclose(matrix, [[0.2, 0.5], [0.7, 0.5]])


def test_iqm_matches_a_hand_computation_and_its_ci_contains_it():
    # 2 seeds x 4 contexts, one episode each: sorted 0, .1, .2, .3, .4, .5, .6, 5 -> middle 50%: .2 .3 .4 .5
    cells = [[[0.0], [0.4], [0.2], [5.0]], [[0.6], [0.1], [0.5], [0.3]]]
    report = iqm_report(small_table(cells), reps=2000)
    assert len(report) == 1
    r = report.iloc[0]
    assert r["value"] == pytest.approx((0.2 + 0.3 + 0.4 + 0.5) / 4)
    assert r["value"] == pytest.approx(rly_metrics.aggregate_iqm(np.array([[0, 0.4, 0.2, 5], [0.6, 0.1, 0.5, 0.3]])))
    assert r["ci_low"] <= r["value"] <= r["ci_high"] and r["ci_low"] < r["ci_high"]
    assert (r["num_runs"], r["num_contexts"], r["reps"]) == (2, 4, 2000)
    assert interquartile_mean([[0.0, 0.4, 0.2, 5.0], [0.6, 0.1, 0.5, 0.3]]) == pytest.approx(0.35)


def test_bootstrap_is_reproducible_and_leaves_numpy_alone():
    table = synthetic_table()
    np.random.seed(123)
    expected_next = np.random.rand()
    np.random.seed(123)
    a = iqm_report(table, reps=300, seed=7)
    assert np.random.rand() == expected_next  # the global generator was restored
    b = iqm_report(table, reps=300, seed=7)
    c = iqm_report(table, reps=300, seed=8)
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a["ci_low"], c["ci_low"])


def test_report_per_regime_counts_the_grid_contexts():
    table = synthetic_table()
    report = iqm_report(table, metrics=("iqm", "mean"), reps=200)
    counts = GRID.regime_counts()
    for _, r in report.iterrows():
        assert r["num_contexts"] == counts[r["regime"]] and r["num_runs"] == 3
        assert r["ci_low"] <= r["value"] <= r["ci_high"]
    iqm = report[report["metric"] == "iqm"].set_index(["regime", "variant"])["value"]
    assert iqm["extrapolate", "dali-s"] > iqm["extrapolate", "dreamer-dr"] + 0.1
    assert set(report["variant"]) == {"dreamer-dr", "dali-s"}  # random rows are not a variant to report


def test_probability_of_improvement_identity_and_dominance():
    table = synthetic_table()
    same = poi_report(table, pairs=[("dali-s", "dali-s")], reps=500)
    assert (same["poi"] == 0.5).all()
    assert ((same["ci_low"] <= 0.5) & (same["ci_high"] >= 0.5)).all()
    x = small_table([[[0.9], [0.8]], [[0.7], [0.95]]], variant="x")
    y = small_table([[[0.1], [0.2]], [[0.3], [0.0]], [[0.6], [0.5]]], variant="y")
    both = pd.concat([x, y])
    dominating = poi_report(both, variant="x", reps=500).iloc[0]
    assert (dominating["poi"], dominating["ci_low"], dominating["ci_high"]) == (1.0, 1.0, 1.0)
    assert poi_report(both, pairs=[("y", "x")], reps=100).iloc[0]["poi"] == 0.0
    out = poi_report(table, variant="dali-s", regimes=["extrapolate"], reps=200).iloc[0]
    assert out["variant_y"] == "dreamer-dr" and out["poi"] > 0.9


def test_vectorised_poi_equals_rliables():
    rng = np.random.default_rng(1)
    for shape_x, shape_y in [((5, 7), (5, 7)), ((3, 4), (6, 4))]:
        x = rng.integers(0, 4, shape_x).astype(float)  # many ties
        y = rng.integers(0, 4, shape_y).astype(float)
        assert probability_of_improvement(x, y) == pytest.approx(rly_metrics.probability_of_improvement(x, y))


def test_a_missing_variant_or_regime_fails_before_any_bootstrap(monkeypatch):
    table = synthetic_table()

    def no_work(*args, **kwargs):
        raise AssertionError("the bootstrap ran before the request was checked")

    monkeypatch.setattr(rly, "get_interval_estimates", no_work)
    with pytest.raises(ValueError, match=r"asks for variant \['dali-d'\]"):
        iqm_report(table, variants=["dali-s", "dali-d"])
    no_mixed = table[~((table["variant"] == "dali-s") & (table["regime"] == "mixed"))]
    with pytest.raises(ValueError, match="no rows of variant 'dali-s' for task .* regime 'mixed'"):
        iqm_report(no_mixed, regimes=["interpolate", "mixed"])
    with pytest.raises(ValueError, match=r"unknown regimes \['ood'\]"):
        iqm_report(table, regimes=["ood"])
    with pytest.raises(ValueError, match=r"asks for modality \['pixels'\]"):
        poi_report(table, variant="dali-s", modalities=["pixels"])
    with pytest.raises(KeyError, match="run normalize_scores"):
        iqm_report(table.drop(columns="normalized_score"))
    lacking = table[~((table["variant"] == "dali-s") & (table["seed"] == 2) & (table["context_index"] == 1))]
    with pytest.raises(ValueError, match=re.escape("no episode of seed 2 under context {'context_index': 1}")):
        iqm_report(lacking, regimes=["extrapolate"])


def test_incomplete_cells_can_be_dropped_and_poi_needs_the_same_contexts():
    table = synthetic_table()
    lacking = table[~((table["variant"] == "dali-s") & (table["seed"] == 2) & (table["context_index"] == 1))]
    report = iqm_report(lacking, regimes=["extrapolate"], incomplete="drop", reps=100).set_index("variant")
    assert report.loc["dali-s", "num_contexts"] == GRID.regime_counts()["extrapolate"] - 1
    without = table[~((table["variant"] == "dali-s") & (table["context_index"] == 1))]  # no seed has it
    with pytest.raises(ValueError, match="evaluated on different contexts"):
        poi_report(without, variant="dali-s", regimes=["extrapolate"], reps=50)
    dropped = poi_report(without, variant="dali-s", regimes=["extrapolate"], reps=50, incomplete="drop").iloc[0]
    assert dropped["num_contexts"] == GRID.regime_counts()["extrapolate"] - 1


def test_pooling_training_sets_needs_their_column():
    table = synthetic_table(seeds=(0,))
    pooled = pd.concat([table.assign(train_set="single_0"), table.assign(train_set="double")])
    with pytest.raises(ValueError, match="add the column that tells them apart"):
        iqm_report(pooled, reps=50)
    report = iqm_report(pooled, reps=50, context_columns=("train_set", "context_index"))
    counts = report.set_index("regime")["num_contexts"].to_dict()
    assert counts == {r: 2 * n for r, n in GRID.regime_counts().items()}


# Figures -----------------------------------------------------------------------------------------------------


def assert_png(path, min_bytes=5000):
    from matplotlib import image

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > min_bytes
    pixels = image.imread(path)
    assert pixels.shape[0] > 100 and pixels.shape[1] > 100 and pixels[..., :3].std() > 0.01


def test_iqm_and_poi_figures(tmp_path):
    table = synthetic_table()
    report = iqm_report(table, reps=100)
    assert_png(plot_iqm(report, tmp_path / "iqm.png", variants=["dali-s", "dreamer-dr"]))
    assert_png(plot_poi(poi_report(table, variant="dali-s", reps=100), tmp_path / "poi.png"))
    with pytest.raises(ValueError, match="must end in .png"):
        plot_iqm(report, tmp_path / "iqm.pdf")
    with pytest.raises(ValueError, match=r"no variants \['dali-d'\]"):
        plot_iqm(report, tmp_path / "x.png", variants=["dali-d"])


def test_heatmap_cells_hold_the_mean_over_seeds_and_episodes(tmp_path):
    table = synthetic_table()
    data = heatmap_data(table, task=TASK, variant="dali-s", modality="featurized")
    assert data.values.shape == (8, 7) and (data.counts == 3 * 2).all()
    assert data.rows == tuple(sorted(GRID.features[0].grid_coarse))
    assert data.train_rows == (3, 4) and data.train_columns == (2, 3)  # {4.9, 14.7} x {0.15, 0.45}
    for i, g in enumerate(data.rows):
        for j, s in enumerate(data.columns):
            sel = table[
                (table["variant"] == "dali-s") & np.isclose(table["gravity"], g) & np.isclose(table["string_length"], s)
            ]
            assert data.values[i, j] == pytest.approx(sel["return"].mean())
    # inside the training box every context is interpolate; the corner cells are extrapolate, lower
    assert data.values[3:5, 2:4].min() > data.values[0, 0]
    scored = heatmap_data(table, task=TASK, variant="dali-s", value="normalized_score")
    assert np.nanmax(scored.values) < 1.5
    assert_png(plot_heatmaps(table, tmp_path / "heat.png", task=TASK, variants=["dreamer-dr", "dali-s"]))


def test_learning_curves_mean_and_band_over_unaligned_seeds(tmp_path):
    a = pd.DataFrame({"step": [0, 100, 200], "return": [0.0, 100.0, 200.0]})
    b = pd.DataFrame({"step": [0, 50, 150], "return": [10.0, 60.0, 110.0]})
    data = learning_curve_data([a, b]).set_index("step")
    assert data.index.tolist() == [0, 50, 100, 150, 200]
    assert data.loc[100, "mean"] == pytest.approx((100.0 + 85.0) / 2)  # b interpolated at 100: 85
    assert (data.loc[100, "min"], data.loc[100, "max"]) == (85.0, 100.0)
    assert data.loc[200, "num_seeds"] == 1 and data.loc[200, "mean"] == 200.0  # b stops at 150
    path = tmp_path / "logs.csv"
    pd.concat([a.assign(seed=0), b.assign(seed=1)]).to_csv(path, index=False)
    pd.testing.assert_frame_equal(learning_curve_data(path), learning_curve_data([a, b]))
    torchrl_logs = []  # TorchRL's CSVLogger writes "step,value" rows without a header
    for seed, frame in enumerate([a, b]):
        torchrl_logs.append(tmp_path / f"seed{seed}" / "return.csv")
        torchrl_logs[-1].parent.mkdir()
        frame.to_csv(torchrl_logs[-1], index=False, header=False)
    pd.testing.assert_frame_equal(learning_curve_data(torchrl_logs), learning_curve_data([a, b]))
    with pytest.raises(KeyError, match="lacks the columns \\['return'\\]"):
        learning_curve_data(a.rename(columns={"return": "score"}))
    assert_png(plot_learning_curves({"dali-s": path, "dreamer-dr": [a]}, tmp_path / "curves.png"))


def test_default_reps_is_at_least_2000():
    assert aggregate.DEFAULT_REPS >= 2000
    import inspect

    for fn in (iqm_report, poi_report):
        assert inspect.signature(fn).parameters["reps"].default == aggregate.DEFAULT_REPS


def test_random_rows_of_another_modality_do_not_set_the_default_modalities():
    # pixels agents, featurized random rows: pooled by the normalisation, and no modality of their own
    table = synthetic_table(modality="pixels")
    table.loc[table["variant"] == "random", "modality"] = "featurized"
    iqm = iqm_report(table, reps=20)
    assert set(iqm["modality"]) == {"pixels"}
    assert set(iqm["variant"]) == {"dreamer-dr", "dali-s"}
    poi = poi_report(table, variant="dali-s", reps=20)
    assert set(poi["modality"]) == {"pixels"} and set(poi["variant_y"]) == {"dreamer-dr"}
