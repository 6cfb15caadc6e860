"""The study driver (torchrl-dali study): its plan, what it skips, and the summary it writes."""

import json

import pandas as pd
import pytest

from torchrl_dali.cli import study
from torchrl_dali.evaluation.analysis.study_report import collect_encoder_figures, collect_probe_scores, write_summary

TASK = "ball_in_cup-catch"


def _args(tmp_path, *extra):
    return study.parse_args(
        ["--preset", "test", "--variants", "dreamer-dr", "dali-s-x", "--seeds", "0", "1"]
        + ["--out", str(tmp_path / "out"), "--runs-dir", str(tmp_path / "runs"), *extra]
    )


def _finish(run_dir):
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text(json.dumps({"finished": True}))


def test_the_plan_waits_for_the_budget_then_lists_runs_and_marks_what_is_done(tmp_path, capsys):
    args = _args(tmp_path)
    lines = study.plan(args)
    assert "budget [to do]" in lines[2] and lines[-1].startswith("train / evaluate / report: wait for the budget")
    with pytest.raises(ValueError, match=r"no finished budget phase .* run --phases budget first or pass --steps"):
        study.train_steps(args)
    # A finished budget fixes the env steps of every run; finished runs are marked done.
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "budget.json").write_text(json.dumps({"done": True, "steps": 160, "curve": []}))
    assert study.train_steps(args) == 160
    runs = study.planned_runs(args, 160)
    assert [(v, s) for v, s, _ in runs] == [("dreamer-dr", 0), ("dreamer-dr", 1), ("dali-s-x", 0), ("dali-s-x", 1)]
    assert runs[1][2].name == f"{TASK}_dreamer-dr_featurized_double_s1"
    _finish(runs[1][2])
    text = "\n".join(study.plan(args))
    assert "budget [done]" in text and "train: 4 runs of 160 env steps, 1 finished" in text
    assert f"done  dreamer-dr seed 1: {runs[1][2]}" in text and f"to do dali-s-x seed 0: {runs[2][2]}" in text
    # --dry-run prints the plan and runs nothing; --steps overrides the budget.
    assert study.main([*_argv(tmp_path), "--dry-run", "--steps", "80"]) == 0
    out = capsys.readouterr().out
    assert "train: 4 runs of 80 env steps" in out and not (tmp_path / "out" / "study_log.jsonl").exists()
    # The sweep it launches: equal env steps for every run, the preset's other settings.
    argv = study.sweep_argv(args, 80)
    assert argv[argv.index("--set") + 1] == "total_steps=80" and "--sweep-dir" in argv
    eval_argv = study.evaluate_argv(args, runs)
    assert eval_argv[eval_argv.index("--poi-variant") + 1] == "dali-s-x"
    assert eval_argv[eval_argv.index("--episodes") + 1] == "10"
    # The counterfactual: start states from the default context (840 at the defaults), not the evaluation grid.
    cf = study.counterfactual_argv(_args(tmp_path, "--eval-contexts", "quick"), tmp_path / "runs" / "a")
    assert [cf[cf.index(k) + 1] for k in ("--contexts", "--episodes", "--stride")] == ["default", "84", "50"]


def _argv(tmp_path):
    return ["--preset", "test", "--variants", "dreamer-dr", "dali-s-x", "--seeds", "0", "1",
            "--out", str(tmp_path / "out"), "--runs-dir", str(tmp_path / "runs")]  # fmt: skip


def test_a_control_trains_its_variant_with_its_settings_under_its_own_label(tmp_path):
    args = _args(tmp_path, "--variants", "dali-s-frozen", "dreamer-dr", "--encoder")
    runs = study.planned_runs(args, 80)
    assert [(v, s) for v, s, _ in runs] == [("dali-s-frozen", 0), ("dali-s-frozen", 1), ("dreamer-dr", 0),
                                            ("dreamer-dr", 1)]  # fmt: skip
    assert runs[0][2].name == f"{TASK}_dali-s-frozen_featurized_double_s0"
    control = study.sweeps(args, 80)[1]
    assert control[control.index("--variants") + 1] == "dali-s" and control[control.index("--label") + 1] == (
        "dali-s-frozen"
    )
    assert "agent.freeze_context=true" in control and "agent.freeze_context=true" not in study.sweeps(args, 80)[0]
    # Its command trains dali-s, frozen; the evaluation labels it; only it gets the encoder instrument.
    command = dict(study.sweep_runs(args, 80))[runs[0][2]]
    assert command[command.index("--variant") + 1] == "dali-s" and "agent.freeze_context=true" in command
    assert f"dali-s-frozen={runs[0][2]}" in study.evaluate_argv(args, runs) and str(runs[2][2]) in (
        study.evaluate_argv(args, runs)
    )
    assert [study.has_encoder(v) for v in ("dali-s-frozen", "dali-s-x", "crssm-s", "dreamer-dr")] == [
        True, True, False, False]  # fmt: skip
    jobs = study.analysis_jobs(args, runs, probes=True)
    assert sorted(j.run_dir.name.split("_")[0] for j in jobs) == ["encoder", "encoder", "evaluate"] + ["probe"] * 4
    assert "encoder instrument 0/2 done" in "\n".join(
        study.plan(_args(tmp_path, "--variants", "dali-s-frozen", "--encoder", "--steps", "80"))
    )


def test_evaluation_waits_for_unfinished_runs_and_bad_input_is_rejected(tmp_path, capsys):
    assert study.main([*_argv(tmp_path), "--steps", "80", "--phases", "evaluate"]) == 2
    assert "runs not finished yet (run --phases train)" in capsys.readouterr().err
    assert study.main([*_argv(tmp_path), "--episodes", "0", "--dry-run"]) == 2
    assert "--episodes must be a positive integer, got 0" in capsys.readouterr().err
    assert study.main([*_argv(tmp_path), "--budget-minutes", "0", "--dry-run"]) == 2
    assert "--budget-minutes must be positive, got 0.0" in capsys.readouterr().err
    assert study.main([*_argv(tmp_path), "--variants", "dali-s-chi", "--dry-run"]) == 2
    assert "unknown variants ['dali-s-chi']: the study knows dreamer-dr, crssm-s" in capsys.readouterr().err
    assert study.main([*_argv(tmp_path), "--cf-variants", "dali-s", "--dry-run"]) == 2
    assert "--cf-variants ['dali-s'] are not among --variants ['dreamer-dr', 'dali-s-x']" in capsys.readouterr().err


def test_best_seed_and_the_summary_tables(tmp_path):
    runs = [("dali-s-x", 0, tmp_path / "a"), ("dali-s-x", 1, tmp_path / "b"), ("dreamer-dr", 0, tmp_path / "c")]
    table = pd.DataFrame(
        {
            "variant": ["dali-s-x"] * 4 + ["dreamer-dr"] * 2,
            "seed": [0, 0, 1, 1, 0, 0],
            "normalized_score": [0.1, 0.2, 0.4, 0.3, 0.9, 0.9],
        }  # fmt: skip
    )
    assert study.best_seed_run(table, "dali-s-x", runs) == tmp_path / "b"
    assert study.best_seed_run(table, "dali-d", runs) is None
    # Over several variants: the best (variant, seed) pair, not the best seed of the first variant.
    assert study.best_seed_run(table, ["dali-s-x", "dreamer-dr"], runs) == tmp_path / "c"
    # Probe tables of two runs: ĉ at the trained K only (not the re-encoded K' = 1), h for both, no "fit" rows.
    probe = tmp_path / "probe"
    rows = []
    for feature, window, r2 in (("c_hat", 1, 0.1), ("c_hat", 4, 0.8), ("belief", 0, 0.3)):
        for split in ("fit", "interpolate", "extrapolate"):
            rows.append(dict(feature=feature, window=window, split=split, level="episode", factor="gravity", r2=r2,
                             num_samples=5))  # fmt: skip
    (probe / "dali").mkdir(parents=True)
    pd.DataFrame(rows).to_csv(probe / "dali" / "probe.csv", index=False)
    (probe / "dr").mkdir()
    pd.DataFrame([r for r in rows if r["feature"] == "belief"]).to_csv(probe / "dr" / "probe.csv", index=False)
    scores = collect_probe_scores({"dali": ("dali-s-x", 0), "dr": ("dreamer-dr", 0), "none": ("dali-s", 0)}, probe)
    assert set(scores["split"]) == {"interpolate", "extrapolate"}
    assert sorted(scores[scores["feature"] == "c_hat"]["r2"]) == [0.8, 0.8]
    assert set(scores["run"]) == {"dali", "dr"}
    # The summary: the tables that exist, "Not run yet." for the rest, the machine and commit of each phase.
    out = tmp_path / "out"
    out.mkdir()
    pd.DataFrame(
        {
            "regime": ["interpolate"],
            "variant": ["dali-s-x"],
            "metric": ["iqm"],
            "value": [0.372],
            "ci_low": [0.3],
            "ci_high": [0.45],
            "num_runs": [3],
            "num_contexts": [5],
        }  # fmt: skip
    ).to_csv(out / "iqm.csv", index=False)
    study.log_phase(out, "evaluate", 0.0)
    enc = tmp_path / "encoder"
    figures = {"interpolate": {"r2_episode/gravity": 0.6, "swap_ratio": 1.5}}
    (enc / "dali").mkdir(parents=True)
    (enc / "dali" / "encoder.json").write_text(json.dumps({"trained": figures, "initial": {
        "interpolate": {"r2_episode/gravity": 0.25, "swap_ratio": 1.0}}}))  # fmt: skip
    encoder = collect_encoder_figures({"dali": ("dali-s-x", 0), "dr": ("dreamer-dr", 0)}, enc)
    assert list(encoder["delta"]) == pytest.approx([0.35, 0.5]) and set(encoder["run"]) == {"dali"}
    text = write_summary(out, probes=scores, encoder=encoder).read_text()
    assert "| dali-s-x | 0 | interpolate | 0.60 / 0.25 | 1.50 / 1.00 |" in text
    assert "| interpolate | dali-s-x | iqm | 0.372 | 0.300 | 0.450 | 3 | 5 |" in text
    assert "| dali-s-x | c_hat | gravity | 0.800 | 0.800 |" in text  # columns in regime order
    record = json.loads((out / "study_log.jsonl").read_text())
    assert record["phase"] == "evaluate" and record["cores"] >= 1 and len(record["load"]) == 3
    assert record["commit"] is None or len(record["commit"]) == 40
    assert text.count("Not run yet.") == 3  # budget, PoI, counterfactual


@pytest.mark.slow
def test_the_study_runs_every_phase_on_tiny_data_and_a_rerun_skips_what_is_done(tmp_path, capsys):
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps([{"gravity": 9.81, "string_length": 0.3}, {"gravity": 14.7, "string_length": 0.15}]))
    argv = ["--preset", "test", "--variants", "dreamer-dr", "dali-s-x", "dali-s-frozen", "--seeds", "0",
            "--out", str(tmp_path / "out"), "--runs-dir", str(tmp_path / "runs"),
            "--budget-max-steps", "80", "--budget-interval", "40", "--budget-contexts", "1",
            "--budget-episodes", "1", "--target", "1e9", "--eval-contexts", str(grid), "--episodes", "1",
            "--reps", "20", "--probe-fit-contexts", "4", "--cf-horizon", "5", "--cf-episodes", "2",
            "--cf-stride", "5", "--quick-analyses", "--encoder", "--cf-variants", "dali-s-x", "dali-s-frozen",
            "--jobs", "1"]  # fmt: skip
    assert study.main(argv) == 0
    out = tmp_path / "out"
    # Each run was evaluated and probed as soon as it was trained, so the evaluate phase ran no episode.
    names = [f"{TASK}_{variant}_featurized_double_s0" for variant in ("dreamer-dr", "dali-s-x", "dali-s-frozen")]
    logs = tmp_path / "runs" / study.JOB_LOGS
    expected = sorted([f"{job}_{name}" for job in ("evaluate", "probe") for name in names]
                      + [f"encoder_{name}" for name in names[1:]])  # fmt: skip
    assert sorted(p.name for p in logs.iterdir()) == expected
    assert "ran 2 episodes" in (logs / f"evaluate_{names[1]}" / "stdout.log").read_text()
    assert "ran 0 episodes" in capsys.readouterr().out
    budget = json.loads((out / "budget.json").read_text())
    assert budget["done"] and budget["reached_at"] is None and [r["env_steps"] for r in budget["curve"]] == [40, 80]
    assert budget["steps"] == 80 and budget["random_return"] >= 0
    results = pd.read_csv(out / "results.csv")
    assert set(results["variant"]) == {"dreamer-dr", "dali-s-x", "dali-s-frozen", "random"} and len(results) == 4 * 2
    for name in ("iqm.csv", "poi.csv", "probe.csv", "encoder.csv", "summary.md",
                 "figures/iqm_ball_in_cup-catch_featurized.png"):  # fmt: skip
        assert (out / name).is_file(), name
    probes = pd.read_csv(out / "probe.csv")
    assert set(zip(probes["variant"], probes["feature"])) == {
        ("dreamer-dr", "belief"), ("dali-s-x", "belief"), ("dali-s-x", "c_hat"), ("dali-s-frozen", "belief"),
        ("dali-s-frozen", "c_hat")}  # fmt: skip
    # The control's context group never trained: its instrument's trained figures are its initial ones.
    encoder = pd.read_csv(out / "encoder.csv")
    frozen = encoder[encoder["variant"] == "dali-s-frozen"]
    assert len(frozen) and (frozen["delta"].abs() < 1e-9).all() and (encoder["variant"] == "dali-s-x").any()
    assert (out / "counterfactual" / "counterfactual.csv").is_file() or (out / "counterfactual" / "error.txt").is_file()
    phases = [json.loads(line)["phase"] for line in (out / "study_log.jsonl").read_text().splitlines()]
    assert phases == ["budget", "train", "evaluate", "report"]
    # A rerun trains nothing and runs no episode again.
    checkpoint = next((tmp_path / "runs").glob("*dali-s-x*")) / "checkpoints" / "state.pt"
    stamp, episodes = checkpoint.stat().st_mtime_ns, (out / "results.jsonl").read_text()
    assert study.main([*argv, "--phases", "budget", "train", "evaluate"]) == 0
    assert checkpoint.stat().st_mtime_ns == stamp and (out / "results.jsonl").read_text() == episodes
    assert sorted(p.name for p in logs.iterdir()) == expected  # and started no analysis job
