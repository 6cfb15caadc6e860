"""Counterfactual analysis: AUC ranking on a synthetic imagination, its statistics, the world-model adapter."""

import numpy as np
import pytest
import torch

pytest.importorskip("pandas")
sk_metrics = pytest.importorskip("sklearn.metrics")
pytest.importorskip("matplotlib")

from torchrl_dali.evaluation.analysis.counterfactual import (  # noqa: E402
    CounterfactualProtocol,
    auc_permutation_test,
    bootstrap_auc,
    counterfactual_signs,
    cross_validated_probabilities,
    imagine_pair,
    make_classifier,
    perturbation_scales,
    plot_auc,
    plot_frame_strip,
    plot_trajectories,
    rank_dimensions,
    roc_auc,
    world_model_imagination,
)
from torchrl_dali.modules.actor_critic import make_actor  # noqa: E402
from torchrl_dali.modules.world_model import ContextWorldModel  # noqa: E402

H, DT = 16, 0.3


def oscillator(start, context):
    """Dimension 0 of the context sets the frequency; the others do nothing. Same noise on every call."""
    noise = torch.randn(len(start), H, 2, generator=torch.Generator().manual_seed(0))
    w = (1.0 + 0.3 * context[:, :1]).clamp_min(0.2)
    t = torch.arange(H) * DT
    x = start[:, :1] * torch.cos(w * t) + start[:, 1:] / w * torch.sin(w * t)
    v = -start[:, :1] * w * torch.sin(w * t) + start[:, 1:] * torch.cos(w * t)
    return torch.stack([x, v], -1) + 0.05 * noise


def protocol(n=60, d=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return CounterfactualProtocol(oscillator, torch.randn(n, 2, generator=g), torch.randn(n, d, generator=g))


@pytest.fixture(scope="module")
def report():
    return rank_dimensions(protocol(d=2), multiples=(1.0, 2.0), bootstrap=200, permutations=200, top=2)


def test_the_dimension_that_changes_the_dynamics_ranks_first(report):
    t = report.table.set_index(["multiple", "dim"])
    for multiple in (1.0, 2.0):
        assert report.ranking(multiple)[0] == 0
        auc0, auc1 = t.loc[(multiple, 0), "auc"], t.loc[(multiple, 1), "auc"]
        assert auc0 > auc1 + 0.1
        assert auc1 == pytest.approx(0.5, abs=0.02)  # identical trajectories: no signal, and no leakage below 0.5
        assert t.loc[(multiple, 0), "ci_low"] <= auc0 <= t.loc[(multiple, 0), "ci_high"]
    assert t.loc[(2.0, 0), "auc"] > t.loc[(1.0, 0), "auc"] + 0.1  # a larger perturbation is easier to detect
    assert t.loc[(2.0, 0), "ci_low"] > 0.6
    assert t.loc[(2.0, 0), "delta"] == pytest.approx(2 * t.loc[(1.0, 0), "delta"])
    tests = report.tests.set_index(["multiple", "dim_a", "dim_b"])
    assert tests.loc[(2.0, 0, 1), "p_value"] < 0.05 and tests.loc[(2.0, 0, 1), "auc_gap"] > 0.1
    assert report.labels.tolist() == [0] * 60 + [1] * 60
    assert report.probabilities[(1.0, 0)].shape == (120,)


def test_splitting_twins_across_folds_biases_an_inert_dimension_below_chance():
    p = protocol()
    original, counterfactual = imagine_pair(p, 1, 1.0)
    x = torch.cat([original, counterfactual]).reshape(120, -1).numpy()
    y = np.repeat([0, 1], 60)
    clf = make_classifier(0, svm=False, adaboost=False)
    naive = roc_auc(y, cross_validated_probabilities(x, y, classifier=clf))
    grouped = roc_auc(y, cross_validated_probabilities(x, y, classifier=clf, groups=np.tile(np.arange(60), 2)))
    assert naive < 0.35 and grouped == pytest.approx(0.5)


def test_auc_bootstrap_and_permutation_statistics():
    rng = np.random.default_rng(0)
    y = np.repeat([0, 1], 100)
    strong = y + rng.normal(0, 0.7, 200)
    weak = y + rng.normal(0, 3.0, 200)
    assert roc_auc(y, strong) == pytest.approx(sk_metrics.roc_auc_score(y, strong))
    assert roc_auc(y, np.r_[np.zeros(100), np.ones(100)] * 0 + 1) == 0.5  # all tied
    low, high = bootstrap_auc(y, strong, resamples=500)
    assert low < roc_auc(y, strong) < high and high - low < 0.2
    low_g, high_g = bootstrap_auc(y, strong, resamples=500, groups=np.tile(np.arange(100), 2))
    assert low_g < roc_auc(y, strong) < high_g
    gap, p = auc_permutation_test(y, strong, weak, iterations=1000)
    assert gap == pytest.approx(roc_auc(y, strong) - roc_auc(y, weak)) and p < 0.01
    gap, p = auc_permutation_test(y, strong, strong * 3 + 1, iterations=200)  # same ranks: no difference
    assert gap == 0 and p == 1.0
    with pytest.raises(ValueError, match="both labels"):
        roc_auc(np.ones(4), np.arange(4.0))


def test_protocol_and_pair_validation():
    with pytest.raises(ValueError, match="context must be"):
        CounterfactualProtocol(oscillator, torch.zeros(3, 2), torch.zeros(3))
    p = protocol(n=8)
    with pytest.raises(ValueError, match="dim must be in"):
        imagine_pair(p, 3, 1.0)
    bad = CounterfactualProtocol(lambda s, c: torch.zeros(len(c), 4), p.start, p.context)
    with pytest.raises(ValueError, match="imagine must return"):
        imagine_pair(bad, 0, 1.0)
    with pytest.raises(ValueError, match=r"dims \[5\] are out of range"):
        rank_dimensions(p, dims=[5])
    scales = perturbation_scales(p.context, multiple=0.5)
    torch.testing.assert_close(scales, 0.5 * p.context.double().std(0, unbiased=False))


def tiny_world_model(integration, context_dim=3, obs=5, act=2):
    torch.manual_seed(0)
    return ContextWorldModel((obs,), act, size="tiny", integration=integration, context_dim=context_dim)


def start_states(wm, n=6):
    g = torch.Generator().manual_seed(0)
    return {"belief": torch.randn(n, wm.size.deter, generator=g), "observation": torch.randn(n, 5, generator=g)}


@pytest.mark.parametrize("integration", ["shallow", "deep"])
def test_world_model_adapter_imagines_under_the_given_context(integration):
    wm = tiny_world_model(integration)
    wm.train()
    imagine = world_model_imagination(wm, horizon=7)
    start, c = start_states(wm), torch.randn(6, 3)
    torch.manual_seed(42)
    expected_draw = torch.rand(1)
    torch.manual_seed(42)
    out = imagine(start, c)
    assert torch.equal(torch.rand(1), expected_draw)  # the global generator is untouched
    assert out.shape == (6, 7, 5) and wm.training  # the train flag is restored
    assert torch.equal(out, imagine(start, c))  # common random numbers
    shifted = c.clone()
    shifted[:, 0] += 3.0
    assert not torch.allclose(out, imagine(start, shifted))  # shallow: through the start posterior only
    mode = world_model_imagination(wm, horizon=7, latent="mode")
    assert torch.equal(mode(start, c), mode(start, c))


def test_a_per_step_context_acts_from_its_step_on_and_shallow_only_at_the_start():
    """``[N, H, d]`` contexts (the random-sign shift): step τ's ĉ shapes frame τ onwards. Shallow integration puts
    ĉ in the posterior only (paper §4), so there only the start step's ĉ changes anything."""
    for integration in ("deep", "shallow"):
        wm = tiny_world_model(integration)
        imagine = world_model_imagination(wm, horizon=6)
        start, c = start_states(wm), torch.randn(6, 3)
        per_step = c[:, None].repeat(1, 6, 1)
        out = imagine(start, c)
        assert torch.equal(imagine(start, per_step), out)  # constant over the steps: the same imagination
        later = per_step.clone()
        later[:, 3:, 0] += 3.0
        shifted = imagine(start, later)
        assert torch.equal(shifted[:, :3], out[:, :3])  # nothing before step 3 changes
        assert torch.equal(shifted, out) == (integration == "shallow")  # shallow: ĉ after the start does nothing
        first = per_step.clone()
        first[:, 0, 0] += 3.0
        assert not torch.allclose(imagine(start, first), out)  # both: the start posterior sees ĉ_0
    with pytest.raises(ValueError, match=r"per-step context must be \[N, H=6, d\]"):
        imagine(start, per_step[:, :4])


def test_a_recurrence_context_acts_from_the_first_transition_on():
    """``shallow_input="recurrence"`` (the authors' placement): neither the start posterior nor the decoder reads
    ĉ, so a shift leaves the first frame alone and changes the imagination from the first transition on."""
    torch.manual_seed(0)
    wm = ContextWorldModel((5,), 2, size="tiny", integration="shallow", context_dim=3, shallow_input="recurrence")
    imagine = world_model_imagination(wm, horizon=6)
    start, c = start_states(wm), torch.randn(6, 3)
    shifted = c.clone()
    shifted[:, 0] += 3.0
    out, moved = imagine(start, c), imagine(start, shifted)
    assert torch.equal(moved[:, 0], out[:, 0])
    assert not torch.allclose(moved[:, 1], out[:, 1])
    later = c[:, None].repeat(1, 6, 1)
    later[:, 3:, 0] += 3.0
    per_step = imagine(start, later)  # step τ's ĉ enters the transition into frame τ
    assert torch.equal(per_step[:, :3], out[:, :3]) and not torch.allclose(per_step[:, 3:], out[:, 3:])


def test_the_original_decoder_context_leaves_only_the_dynamics_to_the_shift():
    """A deep decoder reads ĉ: a shift shows in the first frame, before any imagined transition. With
    ``decoder_context="original"`` the decoder reads the start's own ĉ, so the first frame (deep: no ĉ in the
    posterior) is the original's and the shift shows from the first transition on, through the recurrence."""
    wm = tiny_world_model("deep")
    start, c = start_states(wm), torch.randn(6, 3)
    shifted = c.clone()
    shifted[:, 0] += 3.0
    paper = world_model_imagination(wm, horizon=6)
    dynamics = world_model_imagination(wm, horizon=6, decoder_context="original")
    own = {**start, "context": c}
    assert torch.equal(dynamics(own, c), paper(start, c))  # the original imagination: both read the same ĉ
    assert not torch.allclose(paper(start, shifted)[:, 0], paper(start, c)[:, 0])
    out = dynamics(own, shifted)
    assert torch.equal(out[:, 0], paper(start, c)[:, 0]) and not torch.allclose(out[:, 1:], paper(start, c)[:, 1:])
    with pytest.raises(KeyError, match=r'decoder_context="original" needs "context" \[N, d\] in the start states'):
        dynamics(start, shifted)
    with pytest.raises(ValueError, match=r"decoder_context must be one of \['shifted', 'original'\], got 'start'"):
        world_model_imagination(wm, decoder_context="start")
    # A shallow decoder reads no ĉ: the two settings imagine the same.
    wm = tiny_world_model("shallow")
    start = start_states(wm)
    same = world_model_imagination(wm, horizon=6, decoder_context="original")({**start, "context": c}, shifted)
    assert torch.equal(same, world_model_imagination(wm, horizon=6)(start, shifted))


def test_recorded_actions_drive_the_imagination_step_by_step():
    wm = tiny_world_model("deep")
    start, c = start_states(wm), torch.randn(6, 3)
    recorded = world_model_imagination(wm, horizon=6, recorded_actions=True)
    zero = world_model_imagination(wm, horizon=6)(start, c)
    assert torch.equal(recorded({**start, "action": torch.zeros(6, 5, 2)}, c), zero)  # zero actions recorded
    actions = torch.zeros(6, 5, 2)
    actions[:, 2] = 1.0  # a_{t+2}: it moves frame t+3 onwards
    out = recorded({**start, "action": actions}, c)
    assert torch.equal(out[:, :3], zero[:, :3]) and not torch.allclose(out[:, 3:], zero[:, 3:])
    with pytest.raises(KeyError, match=r'recorded_actions needs "action" \[N, H - 1, action_dim\] in the start'):
        recorded(start, c)
    with pytest.raises(ValueError, match=r"must be \[N, >= 5, 2\] for horizon 6, got \(6, 4, 2\)"):
        recorded({**start, "action": torch.zeros(6, 4, 2)}, c)
    actor = make_actor(wm.size.feature_dim, 2, hidden=8, layers=1)
    with pytest.raises(ValueError, match="pass actor=None"):
        world_model_imagination(wm, actor=actor, recorded_actions=True)


def test_random_signs_shift_each_step_by_plus_or_minus_delta():
    signs = counterfactual_signs(200, dim=1, seed=3)
    assert torch.equal(signs, counterfactual_signs(200, dim=1, seed=3)) and set(signs.tolist()) == {-1.0, 1.0}
    assert not torch.equal(signs, counterfactual_signs(200, dim=2, seed=3))  # each dimension its own signs
    assert abs(float(signs.mean())) < 0.2  # about as many of each
    echo = CounterfactualProtocol(  # "imagines" the per-step context it is given
        lambda start, c: c if c.dim() == 3 else c[:, None].repeat(1, H, 1), torch.zeros(5), torch.randn(5, 3)
    )
    original, shifted = imagine_pair(echo, 1, 0.5, signs=counterfactual_signs(H, 1))
    expected = torch.zeros(5, H, 3, dtype=original.dtype)
    expected[:, :, 1] = 0.5 * counterfactual_signs(H, 1)
    torch.testing.assert_close(shifted - original, expected)
    with pytest.raises(ValueError, match=r"signs must be \[H\]"):
        imagine_pair(echo, 1, 0.5, signs=torch.ones(2, H))
    with pytest.raises(ValueError, match=r"sign must be one of \['constant', 'random'\], got 'both'"):
        rank_dimensions(echo, sign="both")


def test_the_random_sign_protocol_ranks_the_dimension_that_acts():
    """The per-step ±Δ shift on a model where dimension 0 of ĉ_τ sets the velocity at step τ."""

    def drift(start, context):
        c = context if context.dim() == 3 else context[:, None].expand(-1, H, -1)
        noise = 0.05 * torch.randn(len(start), H, 1, generator=torch.Generator().manual_seed(0))
        return start[:, None, None] + torch.cumsum(0.3 * c[..., :1], 1) + noise

    g = torch.Generator().manual_seed(2)
    p = CounterfactualProtocol(drift, torch.randn(60, generator=g), torch.randn(60, 2, generator=g))
    report = rank_dimensions(p, multiples=(2.0,), sign="random", bootstrap=100, permutations=100, top=2)
    t = report.table.set_index("dim")
    assert report.ranking() == [0, 1] and (t["sign"] == "random").all()
    assert t.loc[0, "auc"] > 0.7 and t.loc[1, "auc"] == pytest.approx(0.5, abs=0.02)


def test_world_model_adapter_without_context_ignores_it_and_can_use_the_actor():
    wm = tiny_world_model("none", context_dim=0)
    start = start_states(wm)
    imagine = world_model_imagination(wm, horizon=5)
    assert torch.equal(imagine(start, torch.zeros(6, 2)), imagine(start, torch.ones(6, 2)))
    actor = make_actor(wm.size.feature_dim, 2, hidden=8, layers=1)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(torch.randn_like(p))  # actions far from zero
    acting = world_model_imagination(wm, horizon=5, actor=actor)
    assert not torch.allclose(acting(start, torch.zeros(6, 2)), imagine(start, torch.zeros(6, 2)))
    with pytest.raises(ValueError, match="latent must be"):
        world_model_imagination(wm, latent="mean")


def test_world_model_adapter_feeds_rank_dimensions():
    wm = tiny_world_model("deep")
    g = torch.Generator().manual_seed(3)
    start = {"belief": torch.randn(30, wm.size.deter, generator=g), "observation": torch.randn(30, 5, generator=g)}
    p = CounterfactualProtocol(world_model_imagination(wm, horizon=4), start, torch.randn(30, 3, generator=g))
    report = rank_dimensions(
        p,
        folds=3,
        bootstrap=20,
        permutations=20,
        top=2,
        classifier=lambda: make_classifier(0, svm=False, mlp=False, adaboost_estimators=10),
    )
    assert sorted(report.table["rank"]) == [1, 2, 3] and len(report.tests) == 1
    assert report.table["auc"].between(0, 1).all()


def assert_png(path, min_bytes=4000):
    from matplotlib import image

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > min_bytes
    assert image.imread(path)[..., :3].std() > 0.01


def test_figures(tmp_path, report):
    assert_png(plot_auc(report, tmp_path / "auc.png"))
    original, counterfactual = imagine_pair(protocol(n=4), 0, 2.0)
    assert_png(
        plot_trajectories(
            original[0], counterfactual[0], tmp_path / "traj.png", variables=[0, 1], names=["position", "velocity"]
        )
    )
    with pytest.raises(ValueError, match="variables must be indices"):
        plot_trajectories(original[0], counterfactual[0], tmp_path / "x.png", variables=[2])
    frames = torch.rand(20, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    assert_png(plot_frame_strip(frames, frames.flip(-1), tmp_path / "frames.png", every=5))
    with pytest.raises(ValueError, match="differ in shape"):
        plot_frame_strip(frames, frames[:10], tmp_path / "x.png")


def test_a_context_the_imagination_ignores_scores_chance_not_an_adaboost_error():
    """A weak agent: ĉ changes nothing, so each trajectory and its counterfactual are twins with opposite labels
    (scikit-learn's AdaBoost raised "worse than random" there); random trajectories: AUC about 0.5."""

    def ignores_context(start, context):
        return start[:, None, :].repeat(1, H, 1)

    def noise(start, context):  # independent of everything, new on every call
        return torch.randn(len(start), H, 2, generator=generator)

    generator = torch.Generator().manual_seed(0)
    g = torch.Generator().manual_seed(3)
    start, context = torch.randn(40, 2, generator=g), torch.randn(40, 2, generator=g)
    kwargs = dict(folds=5, bootstrap=100, permutations=50, top=2)
    inert = rank_dimensions(CounterfactualProtocol(ignores_context, start, context), **kwargs)
    assert inert.table["auc"].tolist() == [0.5, 0.5]
    random = rank_dimensions(CounterfactualProtocol(noise, start, context), **kwargs).table
    assert (abs(random["auc"] - 0.5) < 0.15).all()
    assert ((random["ci_low"] < 0.5) & (random["ci_high"] > 0.5)).all()
    assert (random["ci_high"] - random["ci_low"]).min() > 0.1  # wide: the classifier has nothing to go on
