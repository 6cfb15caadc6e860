"""ContextSteps: which steps of a replay sample get ĉ, with or without gradient, for every variant and option.

The answers are Algorithms 1-4 (paper, Appendix B) as docs/index.md "Decisions the paper leaves open" reads
them. Entry j of a sample holds o_j, a_j and o_{j+1}; its context is the one of the window ending at o_{j+1},
so step j's L_FD transition is (o_{j+1}, a_{j+1}) -> o_{j+2}: the last such step is T - 2.
"""

import itertools
from dataclasses import astuple

import pytest
import torch

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.modules import VARIANTS
from torchrl_dali.objectives.context_steps import ContextSteps, position

K, L = 6, 8


def _steps(span) -> set[int]:
    if span is None:
        return set()
    if isinstance(span, int):
        return {span}
    return set(range(span.start, span.stop))


OPTIONS = list(itertools.product(("all", "end"), ("end", "all"), (None, K - 2, 0)))


@pytest.mark.parametrize("name", list(VARIANTS))
@pytest.mark.parametrize(("fd_targets", "cross_targets", "history"), OPTIONS)
def test_the_steps_follow_algorithms_1_to_4(name, fd_targets, cross_targets, history):
    variant = VARIANTS[name]
    if not variant.learns_context:
        fd_targets = cross_targets = None
    steps = ContextSteps.for_variant(name, K, history=history, fd_targets=fd_targets, cross_targets=cross_targets)
    H = steps.history
    for T in sorted({steps.shortest(), steps.min_length(L), (K - 2) + K + 1, 2 * K + 3} - {0}):
        if T < steps.shortest():
            with pytest.raises(ValueError, match="shorter than the shortest"):
                steps.spans(T)
            continue
        s = steps.spans(T)
        world_model = set(range(H, T))  # the world-model steps: h_0 = 0 at the first (Algorithm 1)
        if not variant.uses_context:  # Dreamer-DR: no context anywhere
            assert s == (None, None, None, None, None, None, False)
            continue
        assert _steps(s.world_model) == world_model  # every world-model step reads its context, detached
        if not variant.learns_context:  # cRSSM: the ground truth, nothing learns from it
            assert (s.gradient, s.no_gradient, s.fd, s.cross, s.unroll) == (None,) * 5
            continue
        transitions = set(range(H, T - 1))  # world-model steps whose next transition is in the sample
        # L_FD: every such step (Algorithms 1 / 3) or the segment end t = T - 2 (Algorithm 2's literal reading).
        assert _steps(s.fd) == (transitions if fd_targets == "all" else {T - 2})
        if not variant.lambda_cross:  # DALI-S / DALI-D: no L_cross, no unroll
            assert s.cross is None and s.unroll is None and not s.reuse
        elif cross_targets == "end":  # Algorithms 2 / 4: ĉ_t against z_t of an RSSM unrolled K steps from zero
            assert s.cross == T - 2
            if H == T - 1 - K:  # the world-model pass starts K steps before t: it is that unroll
                assert s.reuse and s.unroll is None
            else:
                assert not s.reuse and _steps(s.unroll) == set(range(T - 1 - K, T - 1))
                assert position(s.cross, s.unroll) == K - 1  # t is the unroll's last step
        else:  # every step, against the world-model pass's posterior
            assert _steps(s.cross) == transitions and s.unroll is None and not s.reuse
        # ĉ with gradient exactly where a context loss reads it (plus the last world-model step when one
        # pass serves every step); everything the world model or the unroll reads is encoded.
        losses = _steps(s.fd) | _steps(s.cross)
        every_step = fd_targets == "all" or (variant.lambda_cross and cross_targets == "all")
        assert _steps(s.gradient) == (world_model if every_step else losses) >= losses
        encoded = _steps(s.gradient) | _steps(s.no_gradient)
        assert encoded >= world_model | _steps(s.unroll)
        # Nothing before the first step needed (L_FD's segment end T - 2 is a history step when T = H + 1).
        assert min(encoded) == min(world_model | _steps(s.unroll) | _steps(s.fd))
        if every_step:  # no step is encoded twice
            assert not _steps(s.gradient) & _steps(s.no_gradient)


def test_the_minimum_length_holds_the_unroll():
    steps = ContextSteps.for_variant("dali-s-x", K)
    assert steps.min_length(1) == 2 * K - 1 and steps.min_length(20) == K - 1 + 20
    assert ContextSteps.for_variant("dali-s-x", K, cross_targets="all").shortest() == K - 1 + 2
    assert ContextSteps.for_variant("dali-s", K).min_length(3) == K - 1 + 3
    assert ContextSteps.for_variant("crssm-s").min_length(3) == 3
    assert ContextSteps.for_variant("dali-s", K, history=0, fd_targets="end").shortest() == 2  # a transition
    with pytest.raises(
        ValueError, match=f"a sample of {2 * K - 2} steps is shorter than the shortest one, {2 * K - 1}"
    ):
        steps.spans(2 * K - 2)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"source": "oracle"}, "unknown context source 'oracle'"),
        ({"source": "inferred", "window": 4, "fd_targets": "some"}, "unknown fd_targets 'some'"),
        ({"source": "inferred", "window": 4, "fd_targets": "all", "cross_targets": "x"}, "unknown cross_targets 'x'"),
        ({"source": "inferred", "window": 0, "fd_targets": "all"}, "needs a window K >= 1, got 0"),
        ({"source": "ground_truth", "history": -1}, "history must be a non-negative integer, got -1"),
        ({"source": "ground_truth", "fd_targets": "all"}, "has no context losses"),
    ],
)
def test_bad_options_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ContextSteps(**kwargs)


@pytest.fixture(scope="module")
def env():
    return make_env("walker-walk")


@pytest.mark.parametrize(
    ("name", "options"),
    [("dali-s-x", {"cross_context": "held"}), ("dali-s-x", {"cross_context": "window"})]
    + [("dali-s-x", {"cross_targets": "all", "fd_targets": "end"}), ("dali-d", {"history": 2})]
    + [(name, {}) for name in ("dreamer-dr", "crssm-d")],
)
def test_the_agent_loss_uses_the_variants_steps(name, options, env):
    torch.manual_seed(0)
    agent = make_agent(name, env, size="tiny", window=K, **options)
    # Field by field: --import-mode=importlib may load this module twice (its doctests), two ContextSteps classes.
    assert astuple(agent.world_model_loss.steps) == astuple(ContextSteps.for_variant(name, K, **options))
    assert agent.sample_length(L) == agent.world_model_loss.steps.min_length(L)
