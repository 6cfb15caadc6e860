"""What the probe and the counterfactuals pay to collect a trained agent's rollouts: batched runner vs the former loop.

``collect_agent_rollouts`` (``torchrl-dali analyse probe`` / ``counterfactual``) keeps, per step,
what the acting policy computed (``h_t``, ``ĉ_t``, tokens, observations). It used to run one env
per context and ``env.rollout`` one episode at a time with a batch-1 policy
(``reference_rollouts`` of ``tests/reference_episodes.py``, kept as the baseline);
it now goes through the evaluation's batched runner (``--envs`` envs at once). Both are timed
here in the same process, interleaved, on the same contexts and episodes, and the tensors are
compared (the padded batch changes the policy's last bits, which the physics then amplifies).

    OMP_NUM_THREADS=1 python benchmarks/bench_agent_rollouts.py --run runs/study_ball_in_cup-catch/<run> \\
        --contexts 16 --max-steps 200

Without ``--run`` it uses an untrained ``--variant`` agent of the ``test`` preset's shape. The rounds
interleave the two (``harness.py``); ``--json OUT`` also writes the medians, every round and the load.
The quickest run: ``--contexts 2 --max-steps 20 --envs 2 --repeats 1``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the former loop: tests/reference_episodes.py

import harness  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from reference_episodes import reference_rollouts  # noqa: E402

from torchrl_dali.envs import ContextSet, make_env  # noqa: E402
from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts  # noqa: E402


def pick_contexts(task: str, count: int) -> ContextSet:
    grid = ContextSet.evaluation_grid(task)
    picks = np.unique(np.linspace(0, len(grid) - 1, min(count, len(grid))).round().astype(int))
    return ContextSet(task, [grid[int(i)] for i in picks])


def load(args):
    if args.run:
        from torchrl_dali.evaluation.rollouts.runs import load_run

        return load_run(args.run)
    from torchrl_dali.agent import make_agent
    from torchrl_dali.training import make_config

    torch.manual_seed(0)
    config = make_config(args.variant, args.task, preset="test")
    agent = make_agent(args.variant, make_env(args.task), size="tiny", window=args.window)
    agent.policy.eval()
    return SimpleNamespace(config=config, agent=agent)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default=None, help="a trained run directory (default: an untrained agent)")
    parser.add_argument("--task", default="ball_in_cup-catch", help="without --run")
    parser.add_argument("--variant", default="dali-s", help="without --run")
    parser.add_argument("--window", type=int, default=32, help="without --run: the encoder's K")
    parser.add_argument("--contexts", type=int, default=16, help="contexts spread over the grid")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--max-steps", type=int, default=200, help="agent steps per episode (None: full)")
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=2)
    harness.add_json_argument(parser)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    record = harness.Record("bench_agent_rollouts.py", args)
    run = load(args)
    contexts = pick_contexts(run.config.task, args.contexts)
    steps = len(contexts) * args.episodes * args.max_steps
    kwargs = dict(episodes=args.episodes, max_episode_steps=args.max_steps)
    out = {}
    fns = {
        "former loop": lambda: out.update(old=reference_rollouts(run, contexts, **kwargs)),
        "batched": lambda: out.update(new=collect_agent_rollouts(run, contexts, num_envs=args.envs, **kwargs)),
    }
    times = harness.interleaved_rounds(fns, args.repeats, warmup=0)
    old, new = out["old"], out["new"]
    load_avg = os.getloadavg()[0]
    print(
        f"agent rollouts: {run.config.variant} on {run.config.task}, {len(contexts)} contexts x {args.episodes} "
        f"episodes x {args.max_steps} steps, {args.envs} envs, 1 thread, load {load_avg:.1f}"
    )
    rows = record.add_timing("rollouts", times, baseline="former loop", env_steps=steps)
    for name, row in rows.items():
        t = row["median_wall"]
        print(f"  {name:12s} {t:7.1f} s  {steps / t:7.0f} steps/s  {1 / row['ratio_wall']:5.2f}x")
    gap = (new.belief - old["belief"]).abs().amax(dim=(0, 2))  # [T]: the largest |h_t| difference per step
    print(
        f"  h_t batched vs former: largest difference {gap[:5].max():.1e} over the first 5 steps, "
        f"{gap.max():.1e} over all (|h_t| up to {old['belief'].abs().max():.2f}); rounding differences of the "
        f"padded batch grow through the physics, so expect equal statistics, not equal steps"
    )
    record.add("h_t difference", {"first_5_steps": float(gap[:5].max()), "all_steps": float(gap.max())})
    record.write(args.json)


if __name__ == "__main__":
    main()
