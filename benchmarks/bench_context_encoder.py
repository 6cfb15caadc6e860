"""Cost of the world-model loss's context pass: the encoder on built windows vs the window-free path.

``DALIWorldModelLoss`` needs ``ĉ`` of every world-model step: the windows ending
at each next observation of a ``[B, T]`` replay sample, steps ``H .. T-1``. The
reference builds them (``InferredContext.sequence_windows``, ``[B, T, K, D]``)
and runs ``ContextEncoder.forward``; the fast path
(``InferredContext.sequence_contexts`` -> ``ContextEncoder.encode_sequence``)
projects each token once, gathers the projected tokens into the windows and,
without gradients, runs the block in cache-sized chunks that reuse their
buffers. Shapes: the cheap-settings DALI-S-χ update (batch 16, T = 127, H = K - 2 = 62,
K = 64, featurized walker: observation 24 + action 6), at the ``tiny`` (encoder
width 32) and ``small`` (256) presets. Rows: no gradient (the loss's ĉ of the
world-model steps, and ``context_embeddings``), and with gradient, forward +
backward (the ``fd_targets="all"`` pass of DALI-S / DALI-D). CPU time
(``time.process_time``), interleaved rounds (the machine may be shared), best
round; the two paths' outputs are checked equal first.

``--in-update`` also times whole cheap-settings DALI-S-χ updates (``bench_update.py``'s,
tiny preset, batch 16 x 64) with ``InferredContext.sequence_contexts`` swapped
between the two paths in alternating blocks of updates, and the time spent in
that call.

Run with ``OMP_NUM_THREADS=1 python benchmarks/bench_context_encoder.py``
(about a minute; ``--rounds 3`` or ``--skip-small`` for less, ``--in-update``
adds about 40 s).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.context_source import InferredContext
from torchrl_dali.modules.presets import get_preset

OBS, ACT = 24, 6


def sample(batch: int, steps: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random ``(o_t, a_t, is_init, o_{t+1})`` with episode starts at the first step and in the middle."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, steps + 1, OBS, generator=g)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[::2, steps // 2] = True
    return obs[:, :-1], torch.rand(batch, steps, ACT, generator=g) * 2 - 1, is_init, obs[:, 1:].clone()


def reference(context: InferredContext, inputs: tuple, steps: int | slice) -> torch.Tensor:
    steps = steps if isinstance(steps, slice) else slice(steps, None)
    return context(context.sequence_windows(*inputs)[..., steps, :, :])


def fast(context: InferredContext, inputs: tuple, start: int) -> torch.Tensor:
    return context.sequence_contexts(*inputs, start=start)


def cpu_ms(fn, grad: bool) -> float:
    t = time.process_time()
    if grad:
        fn().sum().backward()
    else:
        with torch.no_grad():
            fn()
    return (time.process_time() - t) * 1e3


def in_update(rounds: int, block: int = 4) -> None:
    """Cheap DALI-S-χ updates with the context pass on either path, alternating blocks (one settling update each)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import bench_update

    paths = {"reference": lambda self, *inputs, start=0, stop=None: reference(self, inputs, slice(start, stop))}
    paths["fast"] = InferredContext.sequence_contexts
    spent = [0.0]

    def timed(impl):
        def call(*args, **kwargs):
            t = time.process_time()
            out = impl(*args, **kwargs)
            spent[0] += time.process_time() - t
            return out

        return call

    update = bench_update.Update("dali-s-x", "tiny", overrides=bench_update.cheap_overrides("dali-s-x"))
    batch = bench_update.synthetic_sample(16, update.agent.sample_length(64))
    times = {path: ([], []) for path in paths}
    try:
        for _ in range(rounds):
            for path, impl in paths.items():
                InferredContext.sequence_contexts = timed(impl)
                update(batch)
                for _ in range(block):
                    spent[0], t = 0.0, time.process_time()
                    update(batch)
                    times[path][0].append(time.process_time() - t)
                    times[path][1].append(spent[0])
    finally:
        InferredContext.sequence_contexts = paths["fast"]
    (ref_u, ref_c), (new_u, new_c) = ([min(v) * 1e3 for v in times[p]] for p in paths)
    print(f"cheap dali-s-x update (tiny, 16 x 64, T = {batch.shape[-1]}), best of {rounds * block} per path, CPU ms:")
    print(f"  context pass    reference {ref_c:7.1f}   fast {new_c:7.1f}   {ref_c / new_c:5.2f}x")
    print(f"  whole update    reference {ref_u:7.1f}   fast {new_u:7.1f}   {ref_u / new_u:5.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--window", type=int, default=64)
    parser.add_argument("--skip-small", action="store_true", help="only the tiny preset")
    parser.add_argument("--in-update", action="store_true", help="also time whole cheap-settings DALI-S-χ updates")
    args = parser.parse_args()
    K = args.window
    H = K - 2
    T = H + K + 1  # the cheap-settings DALI-S-χ sample: history K - 2, then K + 1 world-model steps
    inputs = sample(args.batch, T)
    rows = [("tiny", False), ("tiny", True)] + ([] if args.skip_small else [("small", False)])
    print(f"batch {args.batch}, T = {T}, H = {H}, K = {K}, tokens {OBS} + {ACT}; threads {torch.get_num_threads()}")
    cases = {}
    for preset, grad in rows:
        torch.manual_seed(0)
        encoder = ContextEncoder(OBS + ACT, 8, get_preset(preset).context_hidden, max_window=256)
        encoder.update_statistics(torch.randn(1000, OBS + ACT) * 2 + 1)
        context = InferredContext(encoder, K)
        with torch.no_grad():
            torch.testing.assert_close(fast(context, inputs, H), reference(context, inputs, H))
        cases[(preset, grad)] = context
    times = {(row, path): [] for row in rows for path in ("reference", "fast")}
    for _ in range(args.rounds):
        for row, context in cases.items():
            for path, fn in (("reference", reference), ("fast", fast)):
                times[row, path].append(cpu_ms(lambda fn=fn, context=context: fn(context, inputs, H), grad=row[1]))
    print(f"{'preset (width)':18s} {'pass':22s} {'reference ms':>13s} {'fast ms':>9s} {'speed-up':>9s}")
    for preset, grad in rows:
        ref, new = min(times[(preset, grad), "reference"]), min(times[(preset, grad), "fast"])
        width = get_preset(preset).context_hidden
        what = "forward + backward" if grad else "no grad"
        print(f"{preset + f' ({width})':18s} {what:22s} {ref:13.1f} {new:9.1f} {ref / new:8.2f}x")
    if args.in_update:
        in_update(max(1, args.rounds // 2))


if __name__ == "__main__":
    main()
