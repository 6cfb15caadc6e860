"""The results table: rows, validation, normalisation by per-context random returns, files, resuming."""

import json
import math

import pytest
import torch

pd = pytest.importorskip("pandas")

from torchrl_dali.envs import ContextSet  # noqa: E402
from torchrl_dali.evaluation.statistics.scores import (  # noqa: E402
    SCORE_COLUMN,
    ResultsLog,
    completed_episodes,
    episode_rows,
    grid_index,
    normalize_scores,
    random_returns,
    read_results,
    result_row,
    results_table,
    write_results,
)

TASK = "ball_in_cup-catch"


def row(variant="dali-s", seed=0, context=None, index=0, episode=0, ret=500.0, task=TASK, modality="featurized", **kw):
    return result_row(
        variant=variant,
        seed=seed,
        task=task,
        modality=modality,
        context=context or {},
        context_index=index,
        episode=episode,
        episode_return=ret,
        **kw,
    )


def test_result_row_derives_the_regime_and_completes_the_context():
    grid = ContextSet.evaluation_grid(TASK)
    rows = [row(context=c, index=i) for i, c in enumerate(grid)]
    assert [r["regime"] for r in rows] == list(grid.regimes)
    assert rows[0]["string_length"] == 0.3  # the default filled in
    assert row(train_set="double")["train_set"] == "double"  # extra columns are kept


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(context={"gravity": 0.0}), "non-physical value 0.0 for context feature 'gravity'"),
        (dict(context={"actuator_strength": 1.0}), "do not exist for task 'ball_in_cup-catch'"),
        (dict(modality="rgb"), "unknown modality 'rgb'"),
        (dict(episode=-1), "episode must be a non-negative integer"),
        (dict(ret=float("nan")), "episode_return must be finite"),
        (dict(regime="mixed"), "clash with the table's own columns"),
        (dict(task="cartpole-swingup"), "unknown task 'cartpole-swingup'"),
    ],
)
def test_result_row_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        row(**kwargs)


def test_results_table_checks_columns_labels_and_duplicates():
    good = [row(episode=0), row(episode=1)]
    assert len(results_table(good)) == 2
    with pytest.raises(KeyError, match=r"lacks the columns \['return'\]"):
        results_table([{k: v for k, v in r.items() if k != "return"} for r in good])
    with pytest.raises(KeyError, match=r"no context columns \['string_length'\]"):
        results_table([{k: v for k, v in r.items() if k != "string_length"} for r in good])
    mislabelled = [dict(good[0], regime="extrapolate")]
    with pytest.raises(ValueError, match="labelled \\['extrapolate'\\], but that context is 'interpolate'"):
        results_table(mislabelled)
    with pytest.raises(ValueError, match="unknown regimes \\['ood'\\]"):
        results_table([dict(good[0], regime="ood")])
    with pytest.raises(ValueError, match="duplicated episodes"):
        results_table([good[0], good[0]])
    with pytest.raises(ValueError, match="column 'episode' must hold integers"):
        results_table([dict(good[0], episode=0.5)])


def two_context_table():
    """Random returns 100 / 300 under two contexts, an agent scoring 550 / 650."""
    low_g, high_g = {"gravity": 4.9}, {"gravity": 19.6}
    rows = [
        row("random", seed=s, context=low_g, index=0, episode=e, ret=r)
        for s, e, r in [(0, 0, 50.0), (0, 1, 150.0), (1, 0, 100.0)]
    ]
    rows += [row("random", seed=0, context=high_g, index=1, episode=0, ret=300.0)]
    rows += [
        row("dali-s", seed=3, context=low_g, index=0, episode=0, ret=550.0),
        row("dali-s", seed=3, context=high_g, index=1, episode=0, ret=650.0),
    ]
    return results_table(rows)


def test_normalisation_uses_the_random_return_of_the_same_context():
    table = normalize_scores(two_context_table())
    agent = table[table["variant"] == "dali-s"].set_index("context_index")
    assert agent.loc[0, "random_return"] == pytest.approx(100.0)  # mean over seeds and episodes
    assert agent.loc[0, SCORE_COLUMN] == pytest.approx((550 - 100) / (1000 - 100))
    assert agent.loc[1, SCORE_COLUMN] == pytest.approx((650 - 300) / (1000 - 300))
    assert agent.loc[1, "return"] == 650.0  # raw returns kept
    rand = random_returns(table)
    assert sorted(rand["random_return"].tolist()) == [100.0, 300.0]
    assert rand.set_index("gravity").loc[4.9, "random_episodes"] == 3


def test_normalisation_with_per_context_expert_returns():
    experts = [
        {"task": TASK, "gravity": 4.9, "string_length": 0.3, "reference_return": 600.0},
        {"task": TASK, "gravity": 19.6, "string_length": 0.3, "reference_return": 800.0},
    ]
    table = normalize_scores(two_context_table(), reference=experts)
    agent = table[table["variant"] == "dali-s"].set_index("context_index")
    assert agent.loc[0, SCORE_COLUMN] == pytest.approx((550 - 100) / (600 - 100))
    assert agent.loc[1, SCORE_COLUMN] == pytest.approx((650 - 300) / (800 - 300))
    with pytest.raises(ValueError, match="no reference return for 1 evaluated contexts"):
        normalize_scores(two_context_table(), reference=experts[:1])
    with pytest.raises(ValueError, match="reference return equals the random return"):
        normalize_scores(two_context_table(), reference=[dict(experts[0], reference_return=100.0), experts[1]])


def test_normalisation_needs_random_rows_for_every_context():
    table = two_context_table()
    with pytest.raises(ValueError, match="no rows of variant 'random'"):
        normalize_scores(table[table["variant"] != "random"])
    partial = table[~((table["variant"] == "random") & (table["gravity"] == 19.6))]
    with pytest.raises(ValueError, match=r"no random-policy return for 1 evaluated contexts .*19\.6"):
        normalize_scores(partial)


@pytest.mark.parametrize("suffix", [".csv", ".json", ".jsonl"])
def test_files_round_trip_exactly(tmp_path, suffix):
    table = normalize_scores(two_context_table())
    table.loc[0, "return"] = 0.1 + 0.2  # not a short decimal
    path = write_results(table, tmp_path / f"results{suffix}")
    back = read_results(path)
    pd.testing.assert_frame_equal(back, results_table(table), check_dtype=False)
    assert back.loc[0, "return"] == 0.1 + 0.2


def test_log_appends_and_a_new_process_sees_what_is_done(tmp_path):
    path = tmp_path / "log.jsonl"
    log = ResultsLog(path)
    log.append([row(episode=0), row(episode=1)])
    log.append(row(seed=1, episode=0, index=2, context={"gravity": 0.98}))
    assert ResultsLog(path).completed() == {("dali-s", 0, 0, 0), ("dali-s", 0, 0, 1), ("dali-s", 1, 2, 0)}
    assert completed_episodes(path, seed=1) == {("dali-s", 1, 2, 0)}
    assert completed_episodes(tmp_path / "missing.jsonl") == set()
    assert len(ResultsLog(path).read()) == 3
    with pytest.raises(ValueError, match="already in"):
        ResultsLog(path).append(row(episode=1))


def test_a_bad_row_writes_nothing(tmp_path):
    log = ResultsLog(tmp_path / "log.jsonl")
    with pytest.raises(ValueError, match="non-physical"):
        log.append([row(episode=0), dict(row(episode=1), gravity=-1.0)])
    assert len(ResultsLog(tmp_path / "log.jsonl")) == 0
    with pytest.raises(ValueError, match="labelled 'mixed'"):
        log.append(dict(row(), regime="mixed"))


def test_a_torn_last_line_is_dropped_and_the_log_goes_on(tmp_path):
    path = tmp_path / "log.jsonl"
    ResultsLog(path).append([row(episode=0), row(episode=1)])
    text = path.read_text()
    path.write_text(text[: len(text) - 20])  # the process died in the middle of the second line
    log = ResultsLog(path)
    assert log.completed() == {("dali-s", 0, 0, 0)}
    log.append(row(episode=1))
    lines = path.read_text().splitlines()
    assert len(lines) == 2 and all(json.loads(line)["episode"] == i for i, line in enumerate(lines))


def test_completed_refuses_to_mix_tasks_or_modalities(tmp_path):
    log = ResultsLog(tmp_path / "log.jsonl")
    log.append([row(), row(modality="pixels")])
    with pytest.raises(ValueError, match="several values of 'modality'"):
        log.completed()
    assert log.completed(modality="pixels") == {("dali-s", 0, 0, 0)}
    assert log.completed(key=("modality", "episode")) == {("featurized", 0), ("pixels", 0)}


def test_an_interrupted_evaluation_resumes_where_it_stopped(tmp_path):
    """A fake evaluation over a small grid dies after 5 episodes; the rerun skips them and finishes."""
    grid = ContextSet.evaluation_grid(TASK)[:4]
    path = tmp_path / "log.jsonl"
    evaluated = []

    def evaluate(stop_after=math.inf):
        log = ResultsLog(path)
        done = log.completed(task=TASK, modality="featurized")
        for i, context in enumerate(grid):
            for episode in range(2):
                if ("dali-s", 0, i, episode) in done:
                    continue
                if len(evaluated) >= stop_after:
                    raise KeyboardInterrupt
                evaluated.append((i, episode))
                log.append(row(context=context, index=i, episode=episode, ret=10.0 * i + episode))

    with pytest.raises(KeyboardInterrupt):
        evaluate(stop_after=5)
    evaluate()
    assert sorted(evaluated) == [(i, e) for i in range(4) for e in range(2)]  # each episode exactly once
    table = read_results(path)
    assert len(table) == 8 and table["regime"].tolist() == [r for r in grid.regimes for _ in range(2)]


def test_episode_rows_from_any_evaluation_loop():
    grid = ContextSet.evaluation_grid(TASK)
    picked = [grid[3], grid[40], grid[83]]
    float32 = [{k: float(torch.tensor(v, dtype=torch.float32)) for k, v in c.items()} for c in picked]
    rows = episode_rows(
        variant="crssm-d",
        seed=2,
        task=TASK,
        modality="pixels",
        contexts=float32,
        returns=[[1.0, 2.0], [3.0], []],
        first_episode=5,
        train_set="double",
    )
    assert [(r["context_index"], r["episode"]) for r in rows] == [(3, 5), (3, 6), (40, 5)]
    assert [r["regime"] for r in rows] == [grid.regimes[3], grid.regimes[3], grid.regimes[40]]
    assert all(r["train_set"] == "double" and r["seed"] == 2 for r in rows)
    assert grid_index(TASK, picked[2]) == 83
    by_position = episode_rows(
        variant="x",
        seed=0,
        task=TASK,
        modality="pixels",
        contexts=picked,
        returns=[[1.0]] * 3,
        context_indices="position",
    )
    assert [r["context_index"] for r in by_position] == [0, 1, 2]
    with pytest.raises(ValueError, match="is not on the evaluation grid"):
        episode_rows(variant="x", seed=0, task=TASK, modality="pixels", contexts=[{"gravity": 5.5}], returns=[[1.0]])
    with pytest.raises(ValueError, match="one list per context"):
        episode_rows(variant="x", seed=0, task=TASK, modality="pixels", contexts=picked, returns=[[1.0]])
