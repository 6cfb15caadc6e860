"""Cost of a replay sample with zero-padded window history vs the old whole-slice sample.

Baseline: ``make_replay_buffer(sample_length=T, history=0)`` (TorchRL's ``SliceSampler`` of
``T = K - 1 + L`` steps, slices never start before an episode start: the sampler before the
history padding). New: ``make_replay_buffer(sample_length=T, history=K - 1)`` (``L``-step slices
from any start, ``K - 1`` history steps gathered by index and zero-padded before an episode start).
Same storage, same ``B x T`` output; paper sizes ``B = 16, L = K = 64``, 500-step episodes,
featurized walker-sized steps (24 + 6 floats) and 64 x 64 uint8 pixels; contiguous storage
(one env) and the fragmented index (``--envs 2``, episodes interleaved in chunks). Prints the
median milliseconds per sample over interleaved rounds (``harness.py``) and the ratio new / baseline;
``--json OUT`` also writes them, every round's seconds and the load.

    OMP_NUM_THREADS=1 python benchmarks/bench_replay_history.py            # ~1 min
    OMP_NUM_THREADS=1 python benchmarks/bench_replay_history.py --episodes 2 --rounds 3   # seconds
"""

from __future__ import annotations

import argparse

import harness
import torch
from tensordict import TensorDict

from torchrl_dali.training.replay import make_replay_buffer


def episodes(num: int, length: int, pixels: bool, envs: int) -> TensorDict:
    step = torch.arange(length)
    parts = []
    for e in range(num):
        td = TensorDict(
            {
                "observation": torch.randn(length, 24),
                "action": torch.rand(length, 6),
                "is_init": (step == 0).unsqueeze(-1),
                "episode": torch.full((length,), e),
                "step_count": step.unsqueeze(-1),
                "next": {
                    "observation": torch.randn(length, 24),
                    "reward": torch.rand(length, 1),
                    "done": (step == length - 1).unsqueeze(-1),
                    "terminated": torch.zeros(length, 1, dtype=torch.bool),
                    "truncated": (step == length - 1).unsqueeze(-1),
                },
            },
            [length],
        )
        if pixels:
            td.set("pixels", torch.randint(0, 255, (length, 3, 64, 64), dtype=torch.uint8))
            td.set(("next", "pixels"), torch.randint(0, 255, (length, 3, 64, 64), dtype=torch.uint8))
        parts.append(td)
    if envs > 1:  # stored env by env in chunks of 100 steps, as several envs store them
        groups = [parts[g : g + envs] for g in range(0, num, envs)]
        return torch.cat([p[i : i + 100] for group in groups for i in range(0, length, 100) for p in group])
    return torch.cat(parts)


def check_shape(sample: TensorDict, shape: tuple[int, int]) -> None:
    assert sample.shape == shape, (sample.shape, shape)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=30)
    harness.add_json_argument(parser)
    args = parser.parse_args(argv)
    record = harness.Record("bench_replay_history.py", args)
    B, L, K, length = 16, 64, 64, 500
    T = K - 1 + L
    print(f"B={B} L={L} K={K} T={T}, {args.episodes} episodes of {length} steps; ms per sample (median)")
    for pixels in (False, True):
        for envs in (1, 2):
            data = episodes(args.episodes, length, pixels, envs)
            buffers = {}
            for name, history in (("baseline", 0), ("history", K - 1)):
                rb = make_replay_buffer(
                    sample_length=T, history=history, batch_size=B, capacity=len(data), interleaved=envs > 1
                )
                rb.extend(data)
                buffers[name] = rb

            fns = {name: (lambda rb=rb: check_shape(rb.sample(), (B, T))) for name, rb in buffers.items()}
            times = harness.interleaved_rounds(fns, args.rounds, warmup=1)  # warm-up builds the fragmented index
            kind = "pixels" if pixels else "featurized"
            layout = "fragmented (2 envs)" if envs > 1 else "contiguous"
            rows = record.add_timing(f"{kind} {layout}", times, baseline="baseline")
            base, new = (rows[n]["median_wall"] * 1e3 for n in ("baseline", "history"))
            print(f"{kind:10s} {layout:20s} baseline {base:7.2f}  history {new:7.2f}  ratio {new / base:.2f}")
    record.write(args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
