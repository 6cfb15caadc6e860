"""Numbers the docs quote from the code match the code: the presets' settings and the update counts they give.

docs/training.md's "Settings" table and the README's Quickstart restate preset values
(``torchrl_dali/training/config.py`` presets, ``torchrl_dali/modules/presets.py`` sizes). Every value is
read from ``make_config`` here, never restated, so a preset change fails this test until the docs follow.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from torchrl.trainers.algorithms import DreamerV3UpdateRatio

from torchrl_dali.training import make_config

ROOT = Path(__file__).resolve().parents[1]
PRESET_COLUMNS = {"paper": "`--preset paper`", "cpu": "`--preset cpu`", "test": "`--preset test`"}


def planned_updates(config) -> int:
    """The updates a run of ``config`` makes: the loop's schedule (loop.py) replayed over its batches."""
    schedule, steps, updates = DreamerV3UpdateRatio(config.updates_per_env_step), 0, 0
    while steps < config.total_steps:
        steps += config.frames_per_batch
        if steps >= config.prefill_steps:
            updates += schedule(steps) + (config.pretrain_updates if updates == 0 else 0)
    return updates


def settings_table() -> dict[str, dict[str, str]]:
    """``{row label: {preset: cell}}`` of docs/training.md's settings table."""
    section = (ROOT / "docs" / "training.md").read_text().split("\n## Settings", 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|") and not line.startswith("|---")]
    rows = [[cell.strip() for cell in line.strip().strip("|").split("|")] for line in lines]
    header, body = rows[0], rows[1:]
    columns = {preset: next(i for i, h in enumerate(header) if tag in h) for preset, tag in PRESET_COLUMNS.items()}
    return {row[0]: {preset: row[i] for preset, i in columns.items()} for row in body}


def row(table, prefix: str) -> dict[str, str]:
    matches = [label for label in table if label == prefix] or [label for label in table if label.startswith(prefix)]
    assert len(matches) == 1, f"docs/training.md's settings table has no single row starting {prefix!r}: {list(table)}"
    return table[matches[0]]


def numbers(text: str) -> list[float]:
    """The numbers of ``text`` in order (``2,500`` is 2500, ``200K`` 200000, ``1e-4`` 0.0001)."""
    found = re.findall(r"(\d[\d,]*(?:\.\d+)?(?:e-?\d+)?)(K?)", text)
    return [float(n.replace(",", "")) * (1000 if k else 1) for n, k in found]


CONFIGS = {preset: make_config("dali-s-x", "walker-walk", preset=preset) for preset in PRESET_COLUMNS}


@pytest.mark.parametrize("preset", list(PRESET_COLUMNS))
def test_settings_table_matches_the_presets(preset):
    table, c = settings_table(), CONFIGS[preset]
    cell = {prefix: row(table, prefix)[preset] for prefix in ("model", "context encoder", "batch", "train ratio")}
    model = cell["model"]
    assert int(re.search(r"h (\d+)", model).group(1)) == c.model.deter
    assert [int(v) for v in re.search(r"z (\d+)×(\d+)", model).groups()] == [c.model.stoch, c.model.classes]
    if "MLPs" in model:
        assert [int(v) for v in re.search(r"MLPs (\d+)×(\d+)", model).groups()] == [c.model.hidden, c.model.layers]
    if "CNN depth" in model:
        assert int(re.search(r"CNN depth (\d+)", model).group(1)) == c.model.cnn_depth
    assert numbers(cell["context encoder"]) == [c.agent.encoder_hidden or c.model.context_hidden, c.window]
    assert numbers(cell["batch"]) == [c.batch_size, c.sequence_length]
    assert numbers(cell["train ratio"]) == [c.train_ratio, c.updates_per_env_step]
    assert numbers(row(table, "imagination horizon")[preset]) == [c.agent.horizon]
    starts = row(table, "imagination start states")[preset]
    if c.agent.imagination_starts is None:
        assert starts.startswith("all")
    else:
        assert numbers(starts) == [c.agent.imagination_starts, c.batch_size * c.sequence_length]
    rates = numbers(row(table, "learning rates")[preset])
    expected = [c.agent.lr_world_model, c.agent.lr_context, c.agent.lr_actor, c.agent.lr_critic]
    assert rates == (expected[:1] if len(set(expected)) == 1 else expected)
    assert numbers(row(table, "action repeat")[preset])[0] == c.action_repeat
    assert numbers(row(table, "prefill")[preset]) == [c.prefill_episodes]
    assert numbers(row(table, "env steps per collected batch")[preset]) == [c.frames_per_batch]


def test_settings_table_env_steps_and_updates():
    cells = row(settings_table(), "env steps")
    paper = numbers(cells["paper"])
    assert paper == [
        make_config("dali-s-x", "ball_in_cup-catch").total_steps,
        make_config("dali-s-x", "walker-walk").total_steps,
    ]
    cpu, test = CONFIGS["cpu"], CONFIGS["test"]
    assert numbers(cells["cpu"]) == [cpu.total_steps, planned_updates(cpu)]
    assert numbers(cells["test"]) == [test.total_steps, test.max_episode_steps]


def test_readme_quickstart_quotes_the_cpu_preset():
    readme = (ROOT / "README.md").read_text()
    quickstart = readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    command = re.search(r"python examples/train\.py ([^\n`]*)", quickstart).group(1)
    task = re.search(r"--task (\S+)", command).group(1)
    preset = re.search(r"--preset (\S+)", command).group(1)
    config = make_config(re.search(r"--variant (\S+)", command).group(1), task, preset=preset)
    quoted = re.findall(r"([\d,]+) env steps and ([\d,]+) updates", quickstart)
    assert quoted, "the Quickstart no longer says how many env steps and updates its run makes: drop this test"
    for steps, updates in quoted:
        assert (int(steps.replace(",", "")), int(updates.replace(",", ""))) == (
            config.total_steps,
            planned_updates(config),
        )


def test_planned_updates_follows_the_schedule():
    cpu = CONFIGS["cpu"]  # 2,500 steps, 1,000 of prefill, 0.25 updates per step: 1 + (2500 - 1000) / 4
    assert (cpu.total_steps, cpu.prefill_steps, cpu.updates_per_env_step) == (2500, 1000, 0.25)
    assert planned_updates(cpu) == 1 + 375
    assert numbers("2,500 (376 updates) 200K 1e-4 / 3e-5") == [2500, 376, 200_000, 1e-4, 3e-5]


def test_index_page_claims_about_the_window():
    import inspect

    from torchrl_dali.agent import make_agent

    index = (ROOT / "docs" / "index.md").read_text()
    quoted = re.search(r"keeps the context window K = (\d+), which is `make_agent`'s own `window`", index)
    assert quoted, "docs/index.md no longer quotes make_agent's default window: drop this check"
    assert int(quoted.group(1)) == inspect.signature(make_agent).parameters["window"].default
    assert "every preset has L ≥ K" in index
    assert all(c.sequence_length >= c.window for c in CONFIGS.values()), {
        p: (c.sequence_length, c.window) for p, c in CONFIGS.items()
    }
