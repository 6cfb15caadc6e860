"""The benchmark suite's table of goals (:data:`GOALS`), printed as one Markdown table for benchmarks/README.md.

    python benchmarks/goals.py            # prints the table (paste it between the README's goal markers)
    python benchmarks/goals.py --check    # exit 1 when benchmarks/README.md's table is not this one

One entry per goal (a script may have several): ``script`` (in benchmarks/), ``kind`` (``timing``: a ratio
against a baseline measured in the same run; ``quality``: a learning or identification figure; ``check``: a
pass / fail check), ``goal``, ``threshold``, ``last`` (the last measured figure, and whether it met the
threshold) and ``where`` (the file that holds that figure with the command that gave it). When a benchmark
is rerun, update its entry here and paste the printed table into the README; tests/test_bench_harness.py
fails while they differ.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
README = HERE / "README.md"
FIELDS = ("script", "kind", "goal", "threshold", "last", "where")
HEADERS = ("script", "kind", "goal", "threshold", "last measured", "where the figure is")
KINDS = ("timing", "quality", "check")
BEGIN, END = "<!-- goals: begin (python benchmarks/goals.py) -->", "<!-- goals: end -->"

GOALS: tuple[dict[str, str], ...] = (
    dict(
        script="bench_envs.py",
        kind="timing",
        goal="`make_env` steps/s against `DMControlEnv`",
        threshold="≥ 0.9×",
        last="0.55× (not met)",
        where="docs/envs.md",
    ),
    dict(
        script="bench_envs.py",
        kind="timing",
        goal="in-place context change against a CARL XML rebuild",
        threshold="≥ 100× cheaper",
        last="6,437× (met)",
        where="docs/envs.md",
    ),
    dict(
        script="bench_evaluation.py",
        kind="timing",
        goal="`--batched` featurized episodes against the former serial path",
        threshold="≥ 5×",
        last="7.62× ball_in_cup, 5.65× walker (met)",
        where="docs/evaluation.md",
    ),
    dict(
        script="bench_evaluation.py",
        kind="timing",
        goal="the 84 × 50 protocol of one tiny featurized run, one core",
        threshold="≤ 15 min",
        last="9.4 min ball_in_cup (met); walker 15.0-17.4 min extrapolated (not met)",
        where="docs/evaluation.md",
    ),
    dict(
        script="bench_agent_rollouts.py",
        kind="timing",
        goal="the batched runner's agent rollouts against the former one-env loop",
        threshold="> 1×, same statistics",
        last="3.15× trained Dreamer-DR, 4.20× DALI-S (met)",
        where="docs/evaluation.md",
    ),
    dict(
        script="bench_replay_history.py",
        kind="timing",
        goal="a replay sample with window history against the former whole-slice sample",
        threshold="close to 1× (no number set)",
        last="pixels 1.02× / 1.07×; featurized +3-5 ms",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_parallel_envs.py",
        kind="timing",
        goal="collection env steps/s with N envs against 1 env",
        threshold="report (no number set)",
        last="4 serial 1.68×, 4 parallel 1.16×; full loop 1.01×",
        where="docs/training.md",
    ),
    dict(
        script="bench_throughput.py",
        kind="timing",
        goal="training loop time over its updates' time (collection overhead)",
        threshold="close to 1 (no number set)",
        last="1.073",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_context_monitor.py",
        kind="timing",
        goal="the in-training probe of ĉ and its swap test (issue 26) as shares of the loop's wall time",
        threshold="≤ 5 %; swap test ≤ 2 %",
        last="1.48 %; swap test 0.40 % (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_threads.py",
        kind="timing",
        goal="torch's default threads against one thread, shared 2-core machine",
        threshold="≥ 1× (one thread as fast)",
        last="10.3× policy steps, 19.7× compose_loss (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_imports.py",
        kind="timing",
        goal="`torchrl-dali train --help` wall time",
        threshold="about 1 s",
        last="0.46 s (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_update.py",
        kind="timing",
        goal="DALI-S-χ small-preset update against Dreamer-DR",
        threshold="≤ 1.15×",
        last="1.03× (met)",
        where="docs/training.md",
    ),
    dict(
        script="bench_update.py",
        kind="timing",
        goal="tiny-preset updates/s against TorchRL's recipe, CPU time",
        threshold="≥ 5×",
        last="Dreamer-DR 4.9-5.3×; DALI-S-χ 3.8-4.3× (not met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_update_vs_baseline.py",
        kind="timing",
        goal="`cpu`-preset update of this checkout against a baseline checkout, CPU time (the lean stack's retirement)",
        threshold="≤ 1.25×",
        last=(
            "merged code, idle machine: 1.19× DALI-S-χ (met), 1.30× Dreamer-DR (not met); at 6aafcd4, load 1-2: "
            "1.05-1.09×, 1.26-1.33× (scan: 1.13×, 1.30×); `loop` 1.62×, 1.61×"
        ),
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_context_encoder.py",
        kind="timing",
        goal="window-free context pass against the encoder on built windows",
        threshold="> 1×, same values",
        last="1.55-1.77× no grad, 1.10× with grad (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="gpu_check.py",
        kind="timing",
        goal="DALI-S-χ small update on a CUDA GPU against Dreamer-DR",
        threshold="≤ 1.15×",
        last="not run: no GPU lent yet",
        where="benchmarks/README.md",
    ),
    dict(
        script="count_lines.py",
        kind="check",
        goal="the library's `.py` lines (`torchrl_dali/`, `wc -l`)",
        threshold="≤ 14,000",
        last="16,414 at 6aafcd4 (not met; 19,579 at 2dc3297)",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_identifiability.py",
        kind="quality",
        goal="per-episode R² of gravity / string length from ĉ, held-out interpolation",
        threshold="≥ 0.9",
        last="0.931 / 0.948 (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="bench_learning.py",
        kind="quality",
        goal="walker-walk DALI-S-χ return after 60 min on 2 cores",
        threshold="≥ 150 (random ~35)",
        last="168.5 (met)",
        where="docs/training.md",
    ),
    dict(
        script="bench_context_targets.py",
        kind="quality",
        goal="ĉ's held-out R², all-step against end-only L_FD / L_cross targets",
        threshold="picks the default",
        last="not measured on a trained agent",
        where="docs/index.md",
    ),
    dict(
        script="probe_context_limits.py",
        kind="check",
        goal="episodes ending in `PhysicsError` at each allowed bound / past it",
        threshold="none at a bound, some past it",
        last="0/4 at every bound (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="soak_resume.py",
        kind="check",
        goal="a run killed 10 times with `kill -9` and resumed, against an uninterrupted one",
        threshold="identical",
        last="PASS (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="same_results.py",
        kind="check",
        goal="a rerun's results against the committed ones",
        threshold="equal within `--tol`",
        last="840 of 840 episodes after issue 27's refactor; 48 of 48, probes to 4e-14 before (met)",
        where="benchmarks/README.md",
    ),
    dict(
        script="same_gradients.py",
        kind="check",
        goal="every gradient of one update, two checkouts",
        threshold="bit for bit",
        last="equal at `815df72` and after (met)",
        where="docs/results/posterior_gradient.md",
    ),
    dict(
        script="gpu_bundle.py",
        kind="check",
        goal="what one device call sends",
        threshold="≤ 60 MiB",
        last="40.7 MiB (met)",
        where="benchmarks/README.md",
    ),
)


def checked_goals(goals: tuple[dict[str, str], ...] = GOALS, folder: Path = HERE) -> tuple[dict[str, str], ...]:
    """``goals``, each checked for every field, a known kind and a script that exists in ``folder``.

    Raises:
        ValueError: an entry lacks a field or has another, names an unknown kind, or a script not in ``folder``.
    """
    for i, goal in enumerate(goals):
        if set(goal) != set(FIELDS):
            raise ValueError(f"goal {i} has fields {sorted(goal)}; each needs exactly {list(FIELDS)}")
        if goal["kind"] not in KINDS:
            raise ValueError(f"goal {i} ({goal['script']}): kind {goal['kind']!r}; allowed: {list(KINDS)}")
        if not (folder / goal["script"]).is_file():
            raise ValueError(f"goal {i}: script {goal['script']!r} is not in {folder}")
    return goals


def markdown_table(goals: tuple[dict[str, str], ...]) -> str:
    """One row per goal; the script in code, ``|`` in a cell escaped."""
    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    for goal in goals:
        cells = [f"`{goal['script']}`", *(goal[field].replace("|", "\\|") for field in FIELDS[1:])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def readme_table(readme: Path = README) -> str:
    """The text between the README's goal markers (stripped).

    Raises:
        ValueError: the markers are missing.
    """
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        raise ValueError(f"{readme} lacks the goal markers {BEGIN!r} ... {END!r}")
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="compare with benchmarks/README.md instead of printing")
    args = parser.parse_args(argv)
    table = markdown_table(checked_goals())
    if not args.check:
        print(table)
        return 0
    if readme_table() != table:
        print("benchmarks/README.md's goal table is not GOALS': paste python benchmarks/goals.py's", file=sys.stderr)
        return 1
    print("benchmarks/README.md shows GOALS")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
