"""Evaluation of trained runs: loading and validation, resumable grid evaluation, reports, probe, counterfactuals."""

import dataclasses
import importlib.util
import json
import re
import shutil
from pathlib import Path

import pytest
import torch

pd = pytest.importorskip("pandas")
pytest.importorskip("sklearn")

import numpy as np  # noqa: E402

from torchrl_dali.envs import ContextSet  # noqa: E402
from torchrl_dali.evaluation.analysis.agent_counterfactual import analyse_counterfactuals, counterfactual_starts  # noqa: E402
from torchrl_dali.evaluation.analysis.counterfactual import perturbation_scales, world_model_imagination  # noqa: E402
from torchrl_dali.evaluation.analysis.identifiability import probe_agent  # noqa: E402
from torchrl_dali.evaluation.analysis.reports import check_planned_report, report_from_file  # noqa: E402
from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts  # noqa: E402
from torchrl_dali.evaluation.rollouts.grid_evaluation import evaluate_runs, load_contexts  # noqa: E402
from torchrl_dali.evaluation.rollouts.runs import RunLoadError, initial_context_encoder, load_run  # noqa: E402
from torchrl_dali.training import Training, make_config  # noqa: E402

TASK = "ball_in_cup-catch"
ROOT = Path(__file__).parents[1]
# two contexts per side of the training range, short episodes: seconds per evaluation
SMALL_GRID = ContextSet(TASK, [{}, {"gravity": 0.98}])


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory):
    """A tiny trained dali-s run (test preset, CSV logs), made once per session."""
    path = tmp_path_factory.mktemp("trained") / "dali_s"
    config = make_config("dali-s", TASK, preset="test", overrides=["logger=csv"])
    Training(config, path).run()
    return path


@pytest.fixture
def copied_run(run_dir, tmp_path):
    path = tmp_path / "copy"
    shutil.copytree(run_dir, path)
    return path


def _examples(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------------------------------- loading


def test_load_run_restores_the_trained_weights(run_dir):
    run = load_run(run_dir, task=TASK, modality="featurized", variant="dali-s")
    state = torch.load(run_dir / "checkpoints" / "state.pt", weights_only=True)
    key = next(k for k in state["modules"] if k.startswith("world_model_loss.") and "weight" in k)
    loaded = dict(torch.nn.ModuleDict({"world_model_loss": run.agent.world_model_loss}).named_parameters()) | dict(
        torch.nn.ModuleDict({"world_model_loss": run.agent.world_model_loss}).named_buffers()
    )
    assert torch.equal(loaded[key], state["modules"][key])
    assert (run.label, run.seed, run.env_steps) == ("dali-s", 0, 200)
    assert load_run(run_dir / "checkpoints" / "state.pt").config.to_dict() == run.config.to_dict()


@pytest.mark.parametrize("asked", [{"task": "walker-walk"}, {"modality": "pixels"}, {"variant": "dreamer-dr"}])
def test_load_run_refuses_another_task_modality_or_variant(run_dir, asked):
    ((name, value),) = asked.items()
    with pytest.raises(
        RunLoadError, match=rf"config\.json: the run was trained on {name} .* asks for {name} '{value}'"
    ):
        load_run(run_dir, **asked)


def test_truncated_checkpoint_is_named(copied_run):
    state = copied_run / "checkpoints" / "state.pt"
    data = state.read_bytes()
    state.write_bytes(data[: len(data) // 2])
    with pytest.raises(RunLoadError, match=r"state\.pt: unreadable checkpoint .*truncated"):
        load_run(copied_run)


def test_a_bad_or_missing_state_points_to_the_previous_generation_without_taking_it(copied_run):
    checkpoints = copied_run / "checkpoints"
    previous = checkpoints / "state.prev.pt"
    assert previous.is_file()  # (the test preset's run checkpoints more than once)
    (checkpoints / "state.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RunLoadError, match=rf"unreadable checkpoint .*previous generation {re.escape(str(previous))}"):
        load_run(copied_run)
    (checkpoints / "state.pt").unlink()  # (a run stopped between the two renames of a save)
    with pytest.raises(RunLoadError, match=r"missing checkpoints/state\.pt \(the previous generation .*pass it"):
        load_run(copied_run)
    older = load_run(previous)
    assert older.state_path == previous and 0 < older.env_steps < 200
    previous.unlink()
    with pytest.raises(RunLoadError, match=r"missing checkpoints/state\.pt \(the run wrote none yet"):
        load_run(copied_run)


def test_missing_config_is_named_and_the_checkpoint_alone_loads(copied_run):
    (copied_run / "config.json").unlink()
    with pytest.raises(RunLoadError, match=r"incomplete run directory, missing config\.json; pass .*state\.pt"):
        load_run(copied_run)
    assert load_run(copied_run / "checkpoints" / "state.pt").variant == "dali-s"


def test_config_that_disagrees_with_the_checkpoint(copied_run):
    config = json.loads((copied_run / "config.json").read_text())
    config["window"] = 8
    (copied_run / "config.json").write_text(json.dumps(config))
    with pytest.raises(RunLoadError, match=r"describe different runs .*'window': \(4, 8\)"):
        load_run(copied_run)


def test_bad_input_stops_the_cli_before_any_episode(run_dir, copied_run, tmp_path, capsys):
    evaluate = _examples("evaluate").main
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps([{"gravity": 9.81}, {"gravity": -1.0}]))
    cases = [
        ([str(run_dir), "--modality", "pixels"], "trained on modality 'featurized'"),
        ([str(run_dir), "--task", "walker-walk"], "trained on task 'ball_in_cup-catch'"),
        ([str(run_dir), "--contexts", str(grid)], "grid.json: bad context grid: non-physical value -1.0"),
        ([str(run_dir), "--quick", "--variants", "dreamer-dr"], "variants ['dreamer-dr'], but the evaluated runs"),
        ([str(run_dir), "--contexts", "default", "--regimes", "mixed"], "regimes ['mixed'], but the evaluated"),
    ]
    for k, (argv, message) in enumerate(cases):
        out = tmp_path / f"out{k}"
        assert evaluate([*argv, "--out", str(out)]) == 2
        assert message in capsys.readouterr().err
        assert not (out / "results.jsonl").exists()  # nothing ran
    (copied_run / "checkpoints" / "state.pt").write_bytes(b"not a checkpoint")
    assert evaluate([str(copied_run), "--out", str(tmp_path / "bad")]) == 2
    assert f"{copied_run / 'checkpoints' / 'state.pt'}: unreadable checkpoint" in capsys.readouterr().err


def test_grid_files_and_physical_bounds(tmp_path):
    path = tmp_path / "grid.csv"
    path.write_text("gravity,string_length\n4.9,0.3\n19.6,0.6\n")
    grid = load_contexts(TASK, path)
    assert list(grid.regimes) == ["interpolate", "extrapolate"]
    path.write_text("gravity,string_length\n4.9,0.0\n")
    with pytest.raises(ValueError, match=r"grid\.csv: bad context grid: non-physical value 0\.0 .*'string_length'"):
        load_contexts(TASK, path)
    assert len(load_contexts(TASK, None)) == 84


# ------------------------------------------------------------------------------------------- evaluation


def _evaluate(run_dir, out, **kwargs):
    kwargs = {"contexts": SMALL_GRID, "episodes": 2, "max_episode_steps": 10, **kwargs}
    return evaluate_runs([run_dir], out, **kwargs)


def test_evaluation_table_and_normalisation(run_dir, tmp_path):
    result = _evaluate(run_dir, tmp_path / "eval")
    table = result.table
    assert result.ran == 8 and len(table) == 8  # (dali-s + random) x 2 contexts x 2 episodes
    assert sorted(set(table["variant"])) == ["dali-s", "random"]
    assert sorted(set(zip(table["context_index"], table["regime"], strict=True))) == [
        (0, "extrapolate"),
        (7, "interpolate"),
    ]  # grid indices of the default and of gravity 0.98
    for _, row in table.iterrows():
        random_mean = table[(table["variant"] == "random") & (table["context_index"] == row["context_index"])][
            "return"
        ].mean()
        assert row["random_return"] == pytest.approx(random_mean)
        assert row["normalized_score"] == pytest.approx((row["return"] - random_mean) / (1000.0 - random_mean))
    assert (tmp_path / "eval" / "results.csv").is_file() and (tmp_path / "eval" / "results.json").is_file()


def test_interrupted_evaluation_resumes_without_duplicates(run_dir, tmp_path):
    reference = _evaluate(run_dir, tmp_path / "full").table
    out = tmp_path / "resumed"
    first = _evaluate(run_dir, out, episodes=1)  # "interrupted" after one episode per context
    assert first.ran == 4
    log = out / "results.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    log.write_text("".join(lines[:-1]) + lines[-1][:10])  # and a torn last line
    resumed = _evaluate(run_dir, out)
    assert resumed.ran == 5  # the torn episode again, and the 4 missing ones
    key = ["variant", "context_index", "episode"]
    assert not resumed.table.duplicated(key).any() and len(resumed.table) == 8
    a, b = (t.sort_values(key)["return"].tolist() for t in (reference, resumed.table))
    assert a == b  # episodes are seeded by (seed, context, episode): resuming changes nothing
    assert _evaluate(run_dir, out).ran == 0


def test_resuming_with_another_plan_is_refused(run_dir, tmp_path):
    _evaluate(run_dir, tmp_path / "eval", episodes=1)
    with pytest.raises(ValueError, match=r"plan\.json holds an evaluation with another plan .*max_episode_steps"):
        _evaluate(run_dir, tmp_path / "eval", max_episode_steps=20)


def test_resuming_with_another_agent_under_the_same_label_is_refused(run_dir, copied_run, tmp_path):
    out = tmp_path / "eval"
    _evaluate(run_dir, out, episodes=1)
    recorded = json.loads((out / "runs.json").read_text())
    assert list(recorded) == ["dali-s seed 0 (featurized)"]
    assert _evaluate(copied_run / "checkpoints" / "state.pt", out, episodes=1).ran == 0  # the same weights elsewhere
    moved = json.loads((out / "runs.json").read_text())
    assert moved["dali-s seed 0 (featurized)"]["weights"] == recorded["dali-s seed 0 (featurized)"]["weights"]
    recorded = moved
    retrained = load_run(copied_run)
    with torch.no_grad():
        next(retrained.agent.world_model.parameters()).add_(1e-3)
    rows = (out / "results.jsonl").read_text()
    with pytest.raises(
        ValueError, match=r"runs\.json records other agents .*dali-s seed 0 \(featurized\): .*has weights"
    ):
        evaluate_runs([retrained], out, contexts=SMALL_GRID, episodes=2, max_episode_steps=10)
    assert (out / "results.jsonl").read_text() == rows  # refused before any episode
    assert json.loads((out / "runs.json").read_text()) == recorded
    relabelled = evaluate_runs(
        [("dali-s-retrained", retrained)], out, contexts=SMALL_GRID, episodes=1, max_episode_steps=10
    )
    assert relabelled.ran == 2 and "dali-s-retrained seed 0 (featurized)" in json.loads((out / "runs.json").read_text())


def test_evaluation_without_a_run_record_records_its_runs(run_dir, tmp_path):
    out = tmp_path / "eval"
    _evaluate(run_dir, out, episodes=1)
    (out / "runs.json").unlink()  # as written before runs.json existed
    assert _evaluate(run_dir, out).ran == 4
    assert json.loads((out / "runs.json").read_text())["dali-s seed 0 (featurized)"]["path"] == str(run_dir)
    (out / "runs.json").write_text("[]")
    with pytest.raises(ValueError, match=r"runs\.json: not a run record"):
        _evaluate(run_dir, out)


def test_same_label_and_seed_twice_is_refused(run_dir, tmp_path):
    with pytest.raises(ValueError, match="are both 'dali-s' seed 0"):
        evaluate_runs([run_dir, run_dir], tmp_path / "eval", contexts=SMALL_GRID, episodes=1)


@pytest.mark.slow
def test_process_pool_gives_the_serial_rows(run_dir, tmp_path):
    serial = _evaluate(run_dir, tmp_path / "serial", episodes=1).table
    pooled = _evaluate(run_dir, tmp_path / "pool", episodes=1, workers=2, chunk=1).table
    key = ["variant", "context_index", "episode"]
    assert serial.sort_values(key)["return"].tolist() == pooled.sort_values(key)["return"].tolist()


def test_reports_and_their_errors(run_dir, tmp_path):
    out = tmp_path / "eval"
    _evaluate(run_dir, out)
    files = report_from_file(out / "results.jsonl", out, reps=50)
    assert {"iqm", "iqm_ball_in_cup-catch_featurized"} <= set(files)
    assert all(Path(p).stat().st_size > 0 for p in files.values())
    with pytest.raises(ValueError, match=r"results\.jsonl: .*variant \['dreamer-dr'\], but the results table has"):
        report_from_file(out / "results.jsonl", out, variants=["dreamer-dr"], reps=50)
    with pytest.raises(ValueError, match=r"results\.jsonl: .*regime \['mixed'\]"):
        report_from_file(out / "results.jsonl", out, regimes=["mixed"], reps=50)
    with pytest.raises(ValueError, match="unknown regimes"):
        check_planned_report(labels=["a"], regimes=["interpolate"], variants=None, asked_regimes=["extrapolated"])


def test_cli_end_to_end(run_dir, tmp_path, capsys):
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps([dict(c) for c in SMALL_GRID]))
    out = tmp_path / "cli"
    argv = [str(run_dir), "--out", str(out), "--contexts", str(grid), "--episodes", "1", "--max-episode-steps", "10"]
    assert _examples("evaluate").main([*argv, "--reps", "50"]) == 0
    assert "ran 4 episodes" in capsys.readouterr().out
    assert (out / "figures" / "learning_curves.png").is_file()  # from the run's CSV logs
    import pandas as pd

    iqm = pd.read_csv(out / "iqm.csv")
    assert sorted(iqm["regime"]) == ["extrapolate", "interpolate"] and set(iqm["variant"]) == {"dali-s"}
    assert _examples("evaluate").main([*argv, "--no-report"]) == 0
    assert "ran 0 episodes" in capsys.readouterr().out  # resumed: nothing left


def test_cli_per_context_reference_returns(run_dir, tmp_path, capsys):
    import pandas as pd

    out = tmp_path / "reference"
    argv = [str(run_dir), "--out", str(out), "--contexts", "default", "--episodes", "1", "--max-episode-steps", "10"]
    assert _examples("evaluate").main([*argv, "--reference", "not-a-file.txt"]) == 2
    assert "--reference must be a number or an existing .csv / .json file" in capsys.readouterr().err
    assert not out.exists()  # refused before any episode
    default = {name: value for name, value in ContextSet.from_name(TASK, "default")[0].items()}
    expert = tmp_path / "expert.csv"
    pd.DataFrame([{"task": TASK, **default, "reference_return": 500.0}]).to_csv(expert, index=False)
    assert _examples("evaluate").main([*argv, "--reference", str(expert), "--no-report"]) == 0
    table = pd.read_csv(out / "results.csv")
    agent = table[table["variant"] == "dali-s"].iloc[0]
    assert agent["reference_return"] == 500.0
    expected = (agent["return"] - agent["random_return"]) / (500.0 - agent["random_return"])
    assert agent["normalized_score"] == pytest.approx(expected)


# ------------------------------------------------------------------------------------------- probe


@pytest.fixture(scope="module")
def rollouts(run_dir):
    contexts = ContextSet(TASK, [{"gravity": g} for g in (4.9, 7.35, 9.81, 12.25, 14.7, 0.98, 19.6)])
    return collect_agent_rollouts(load_run(run_dir), contexts, episodes=1)


def test_collector_shapes_and_reencoding(rollouts):
    e, t = 7, 40  # contexts x episodes, the test preset's episode length
    assert rollouts.context_embedding.shape == (e, t, 8)
    assert rollouts.belief.shape == (e, t, 32)
    assert rollouts.tokens.shape == (e, t, 8 + 2)  # [o_t, a_{t-1}]
    assert rollouts.observation.shape == (e, t, 8)
    assert rollouts.regime == ["interpolate"] * 5 + ["extrapolate"] * 2
    # the stored tokens re-encoded with the trained K give back the policy's own ĉ_t
    assert torch.allclose(rollouts.reencode(4), rollouts.context_embedding, atol=1e-5)
    assert not torch.allclose(rollouts.reencode(1), rollouts.context_embedding, atol=1e-3)
    with pytest.raises(ValueError, match=r"window must be an integer in \[1, 4\]"):
        rollouts.reencode(5)
    # the actions kept are the ones taken: each token holds the previous step's action
    assert rollouts.action.shape == (e, t, 2)
    torch.testing.assert_close(rollouts.tokens[:, 1:, 8:], rollouts.action[:, :-1])


def test_counterfactual_starts_with_recorded_actions_carry_the_actions_that_followed(rollouts):
    starts = counterfactual_starts(rollouts, "observation", stride=5, recorded_actions=7)
    assert starts.start["action"].shape == (len(starts.context), 7, 2)
    assert int(starts.step.max()) <= 40 - 7  # every start has its 7 actions within the episode
    for i in (0, 5, len(starts.context) - 1):
        e, t = int(starts.episode[i]), int(starts.step[i])
        assert torch.equal(starts.start["action"][i], rollouts.action[e, t : t + 7])
        assert torch.equal(starts.start["observation"][i], rollouts.observation[e, t])
    plain = counterfactual_starts(rollouts, "observation", stride=5)
    assert "action" not in plain.start and len(plain.context) > len(starts.context)
    with pytest.raises(ValueError, match="no start step: first_step=3 with episodes of 40 steps and 40 recorded"):
        counterfactual_starts(rollouts, "observation", recorded_actions=40)


def test_c_hat_changes_with_the_context(rollouts):
    episode_means = rollouts.context_embedding.mean(1)  # [E, d]
    low, high = episode_means[5], episode_means[6]  # gravity 0.98 vs 19.6
    assert (low - high).abs().max() > 1e-3
    # within an episode ĉ moves too (the window slides over new tokens)
    assert rollouts.context_embedding[0].std(0).max() > 1e-4


def test_probe_agent_reports_c_hat_and_belief(rollouts):
    report = probe_agent(rollouts, windows=[1, 2, 4], holdout=0.4)
    s = report.scores
    assert set(s["feature"]) == {"c_hat", "belief"}
    assert sorted(s[s["feature"] == "c_hat"]["window"].unique()) == [1, 2, 4]
    assert {"fit", "interpolate", "extrapolate"} <= set(s["split"])
    # gravity varies on the fit rows (3 contexts, 120 steps): the in-sample ridge fit of the 32-d belief explains
    # most of it (0.69 per step, 0.84 per episode on this checkpoint; a fit on shuffled targets gets ~32/120)
    assert report.r2("belief", "fit", level="window", factor="gravity") > 0.5
    assert report.r2("belief", "fit", level="episode", factor="gravity") > 0.5
    assert set(report.by_step["feature"]) == {"c_hat", "belief"}


def test_probe_agent_fits_on_the_episodes_it_is_given(rollouts):
    fit = [True, False, True, False, True, False, False]  # gravity 4.9, 9.81, 14.7: the rest is evaluated
    report = probe_agent(rollouts, windows=[4], fit_episodes=fit)
    s = report.scores
    rows = s[(s["feature"] == "belief") & (s["level"] == "episode") & (s["factor"] == "gravity")]
    counts = dict(zip(rows["split"], rows["num_samples"], strict=True))
    assert counts == {"fit": 3, "interpolate": 2, "extrapolate": 2}
    with pytest.raises(ValueError, match="fit_episodes has 2 entries, the rollouts 7 episodes"):
        probe_agent(rollouts, windows=[4], fit_episodes=[True, False])
    with pytest.raises(ValueError, match="training-range contexts only"):
        probe_agent(rollouts, windows=[4], fit_episodes=[True] * 7)  # extrapolation episodes among the fit


def test_the_initial_encoder_is_the_one_the_run_started_from(run_dir, tmp_path):
    run = load_run(run_dir)
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    initial = initial_context_encoder(run)
    assert torch.equal(torch.rand(3), expected)  # the caller's random stream is left as it was
    fresh = Training(run.config, tmp_path / "fresh").agent.context.encoder
    for (name, p), q in zip(initial.named_parameters(), fresh.parameters(), strict=True):
        assert torch.equal(p, q), name
    trained = run.agent.context.encoder
    assert any(not torch.equal(p, q) for p, q in zip(initial.parameters(), trained.parameters()))  # dali-s trains φ
    # the token statistics are the run's (no gradient trains them), not a new run's
    assert torch.equal(initial.token_norm.mean, trained.token_norm.mean)
    assert not torch.equal(fresh.token_norm.mean, trained.token_norm.mean)
    assert not initial.training


def test_probe_agent_adds_the_initial_encoders_probe_on_the_same_windows(run_dir, rollouts):
    same = probe_agent(rollouts, windows=[2, 4], holdout=0.4, initial_encoder=rollouts.encoder)
    s = same.scores
    assert set(s["feature"]) == {"c_hat", "c_hat_initial", "belief"}
    trained, initial = (
        s[s["feature"] == f].drop(columns="feature").reset_index(drop=True) for f in same.reports if f != "belief"
    )
    pd.testing.assert_frame_equal(trained, initial)  # the trained encoder as its own baseline: the same probe
    other = probe_agent(
        rollouts, windows=[2, 4], holdout=0.4, initial_encoder=initial_context_encoder(load_run(run_dir))
    )
    o = other.scores
    assert not np.allclose(o[o["feature"] == "c_hat_initial"]["r2"], o[o["feature"] == "c_hat"]["r2"])
    no_encoder = dataclasses.replace(rollouts, encoder=None, tokens=None)
    with pytest.raises(ValueError, match="variant 'dali-s' infers no context: there is no initial encoder to compare"):
        probe_agent(no_encoder, initial_encoder=rollouts.encoder)


# ------------------------------------------------------------------------------------------- counterfactual


def test_counterfactual_on_the_checkpoint_perturbs_only_the_dimension_that_acts(run_dir, rollouts, tmp_path):
    """The analysis of a real checkpoint: inert ĉ dimensions give identical imaginations (AUC exactly 0.5), the
    acting one changes them. Whether a classifier then tells its twins apart depends on the trained weights: in
    shallow integration ĉ acts only through the first posterior sample, whose classes flip from some starts only,
    state by state (the test preset's decoder all but ignores z), so that is left to the synthetic imaginations
    of tests/test_counterfactual.py, where the effect is known."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    run = load_run(run_dir)  # a fresh copy: its weights are edited below
    wm = run.agent.world_model
    first = wm.nets.posterior.obs_rnn_to_post_projector[0]
    d = wm.context_dim
    assert first.in_features == wm.size.deter + wm.embed_dim + d  # [h, e(o), ĉ]: ĉ is the last d inputs
    with torch.no_grad():
        first.weight[:, -d:] = 0.0  # every ĉ dimension inert ...
        # ... but ĉ_1: a different weight per unit, of the size of the other inputs' (one value per column, or a
        # column that dominates the layer, is all but normalised away by the RMSNorm after it)
        first.weight[:, -d + 1] = torch.randn(first.out_features, generator=torch.Generator().manual_seed(0))
    starts = counterfactual_starts(rollouts, wm.obs_key, stride=6)
    imagine = world_model_imagination(wm, horizon=8)
    context = torch.as_tensor(starts.context).float()
    delta = perturbation_scales(starts.context, 3.0)
    original = imagine(starts.start, context)
    changed = []
    for j in range(d):
        shifted = context.clone()
        shifted[:, j] += float(delta[j])
        changed.append(float((imagine(starts.start, shifted) - original).abs().amax((1, 2)).gt(1e-6).float().mean()))
    # The acting dimension changes the imagination from a good share of the starts (which share depends on the
    # trained weights: 0.22 with the 128-unit forward model, 0.25+ before); every inert one from none.
    assert changed[1] > 0.1 and all(c == 0.0 for j, c in enumerate(changed) if j != 1), changed
    small = dict(horizon=8, multiples=(3.0,), stride=6, folds=3, bootstrap=50, permutations=20, top=2)
    fast = lambda: make_pipeline(StandardScaler(), LogisticRegression(max_iter=1000))  # noqa: E731
    analysis = analyse_counterfactuals(run, rollouts, classifier=fast, **small)
    table = analysis.report.table.set_index("dim")
    assert len(table) == d and len(analysis.starts.context) == len(starts.context)
    assert (table.drop(index=1)["auc"] == 0.5).all()  # identical twins: exactly chance
    # a shallow decoder reads no ĉ: decoding with the start's own ĉ changes nothing
    own = analyse_counterfactuals(run, rollouts, classifier=fast, decoder_context="original", **small)
    assert own.report.table.equals(analysis.report.table)
    # the authors' protocol: the episode's own actions, ±3 σ with a random sign per step (shallow: the start's counts)
    authors = analyse_counterfactuals(
        run, rollouts, tmp_path / "authors", actions="recorded", sign="random", classifier=fast, **small
    )
    table = authors.report.table.set_index("dim")
    assert (table["sign"] == "random").all() and (table.drop(index=1)["auc"] == 0.5).all()
    assert authors.starts.start["action"].shape[1:] == (7, 2) and int(authors.starts.step.max()) <= 40 - 7
    assert (tmp_path / "authors" / "figures" / "counterfactual_trajectories.png").is_file()
    with pytest.raises(ValueError, match=r"actions must be one of \['zero', 'policy', 'recorded'\], got 'mine'"):
        analyse_counterfactuals(run, rollouts, actions="mine")
    with pytest.raises(ValueError, match=r"decoder_context must be one of \['shifted', 'original'\], got 'own'"):
        analyse_counterfactuals(run, rollouts, decoder_context="own")
