"""Whether trained runs kept their context group at its initial weights (``agent.freeze_context``).

    python studies/reports/frozen_context_check.py runs/frozen_context/<run> [<run> ...]

For each run, builds the agent a new run of its ``config.json`` starts from (``seeded_env_and_agent``)
and compares it, parameter group by parameter group, with the last checkpoint (resumed from a copy:
the run is not touched). A frozen run prints ``context: equal True`` and moved world-model, actor and
critic groups; exits 1 if a run has ``agent.freeze_context`` and its context group moved.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from _run_replay import opened_run

from torchrl_dali.training.config import load_config_file
from torchrl_dali.training.loop import seeded_env_and_agent


def _initial_groups(run_dir: Path) -> dict[str, list[torch.Tensor]]:
    env, agent = seeded_env_and_agent(load_config_file(run_dir / "config.json"))
    env.close()
    return {g: [p.detach().clone() for p in ps] for g, ps in agent.param_groups.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    args = parser.parse_args()
    failed = False
    for run_dir in args.runs:
        initial = _initial_groups(run_dir)
        with opened_run(run_dir) as run:
            frozen = run.config.agent.freeze_context
            parts = []
            for group, params in run.agent.param_groups.items():
                if not params:
                    continue
                equal = all(torch.equal(p, q) for p, q in zip(params, initial[group], strict=True))
                parts.append(f"{group}: equal {equal}")
                failed |= frozen and group == "context" and not equal
            steps = run.counters.env_steps
        print(f"{run_dir.name} (freeze_context={frozen}, {steps} env steps): " + ", ".join(parts))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
