import numpy as np
import pytest
import torch as th
from conftest import TINY

from sb3_crr import CRR
from sb3_crr.acting import ACTING_MODES, choose_actions
from sb3_crr.distributions import GaussianMixture


def _two_components(batch: int, logits: tuple[float, float]) -> GaussianMixture:
    """Two 1-d components with means -0.5 and 0.5 and the given mixture logits, the same at every state."""
    return GaussianMixture(
        th.tensor(logits).expand(batch, 2),
        th.tensor([[-0.5], [0.5]]).expand(batch, 2, 1),
        th.full((batch, 2, 1), 0.3),
    )


def _q_prefers_positive(candidates: th.Tensor) -> th.Tensor:  # Q(s, a) = 10 a
    return 10.0 * candidates.squeeze(-1)


def _clip(actions: th.Tensor) -> th.Tensor:
    return actions.clamp(-1, 1)


def test_cwp_candidates_follow_the_mixture_weights():
    # the component at +0.5 has weight ~1e-9: CWP samples the policy, so it is (almost) never a candidate and never
    # chosen, although the critic prefers it; the rule over all component means picks it every time
    th.manual_seed(0)
    dist = _two_components(4096, (10.0, -10.7))
    cwp = choose_actions(dist, _q_prefers_positive, "cwp", _clip, n_candidates=4, beta=0.01)
    assert th.all(cwp == -0.5)
    components = choose_actions(dist, _q_prefers_positive, "cwp_components", _clip, beta=0.01)
    assert th.all(components == 0.5)


def test_cwp_chooses_the_better_candidate_when_both_are_likely():
    th.manual_seed(0)
    dist = _two_components(4096, (0.0, 0.0))
    actions = choose_actions(dist, _q_prefers_positive, "cwp", _clip, n_candidates=4, beta=0.01)
    # with 4 candidates drawn 50/50, the better component is among them with probability 1 - 1/16
    assert (actions == 0.5).float().mean().item() == pytest.approx(15 / 16, abs=0.02)
    assert set(actions.unique().tolist()) <= {-0.5, 0.5}  # noise off: candidates are component means


def test_cwp_stochastic_candidates_carry_the_noise_and_greedy_takes_the_best():
    th.manual_seed(0)
    dist = _two_components(2048, (0.0, 0.0))
    actions = choose_actions(dist, _q_prefers_positive, "cwp_stochastic", _clip, n_candidates=4, beta=1.0)
    assert len(actions.unique()) > 1000
    greedy = choose_actions(dist, _q_prefers_positive, "cwp_stochastic", _clip, n_candidates=4, greedy=True)
    assert greedy.mean() > actions.mean()  # the argmax of Q over the same kind of candidates


def _q_prefers_negative(candidates: th.Tensor) -> th.Tensor:  # Q(s, a) = -10 a
    return -10.0 * candidates.squeeze(-1)


def test_cwp_greedy_weighs_the_mixture_weights_against_q_and_has_no_randomness():
    dist = _two_components(8, (0.0, 1.0))  # log-weights -1.31 (mean -0.5) and -0.31 (mean +0.5)
    flat = choose_actions(dist, lambda candidates: th.zeros(candidates.shape[:2]), "cwp_greedy", _clip)
    assert th.all(flat == 0.5)  # a critic that cannot tell the components apart: the likelier component's mean
    assert th.all(choose_actions(dist, _q_prefers_negative, "cwp_greedy", _clip, beta=1.0) == -0.5)  # Q gap 10 > 1
    assert th.all(choose_actions(dist, _q_prefers_negative, "cwp_greedy", _clip, beta=100.0) == 0.5)  # 0.1 < 1
    th.manual_seed(0)
    first = choose_actions(_two_components(512, (0.0, 0.0)), _q_prefers_positive, "cwp_greedy", _clip, beta=10.0)
    th.manual_seed(1)
    again = choose_actions(_two_components(512, (0.0, 0.0)), _q_prefers_positive, "cwp_greedy", _clip, beta=10.0)
    assert th.all(first == 0.5) and th.equal(first, again)
    th.testing.assert_close(
        choose_actions(dist, _q_prefers_positive, "cwp_greedy", _clip, beta=3.0),
        choose_actions(dist, _q_prefers_positive, "cwp", _clip, beta=3.0, greedy=True),
    )


def test_deterministic_is_the_most_likely_components_mean_and_stochastic_samples():
    dist = _two_components(512, (2.0, 0.0))
    assert th.all(choose_actions(dist, _q_prefers_positive, "deterministic", _clip) == -0.5)
    stochastic = choose_actions(dist, _q_prefers_positive, "stochastic", _clip)
    assert len(stochastic.unique()) > 400 and stochastic.abs().max() <= 1


def _learned_on_cartpole(batch: int) -> GaussianMixture:
    """
    The 5-component mixture a CRR with a scalar critic (binary max, 10k steps, seed 0) learned on the embedded
    cartpole-swingup dataset, at the evaluation's first state: a broad component of the largest weight (0.35) in
    the middle and narrow ones at the action bounds. Its most likely component's mean (-0.2) does nothing useful:
    that model returned 0.2 acting by it, 459 by the densest mean (-0.99) (5 episodes).
    """
    weights = th.tensor([0.26, 0.35, 0.04, 0.06, 0.29])
    means = th.tensor([-0.99, -0.2, 0.83, 0.4, -0.98])
    stds = th.tensor([0.03, 0.3, 0.07, 0.19, 0.09])
    column = (batch, 5, 1)
    return GaussianMixture(weights.log().expand(batch, 5), means[:, None].expand(column), stds[:, None].expand(column))


def test_densest_takes_the_narrow_component_where_a_broad_one_has_the_largest_weight():
    dist = _learned_on_cartpole(3)
    assert th.all(choose_actions(dist, _q_prefers_positive, "deterministic", _clip) == -0.2)  # the largest weight
    densest = choose_actions(dist, _q_prefers_positive, "densest", _clip)
    assert th.all(densest == -0.99)
    # it is the mixture's highest density among the component means, and on equal widths the most likely component
    assert th.all(dist.log_prob(densest) >= dist.log_prob(dist.component_means()).max(dim=0).values)
    assert th.all(choose_actions(_two_components(4, (2.0, 0.0)), _q_prefers_positive, "densest", _clip) == -0.5)


def test_densest_of_one_gaussian_is_its_mean():
    dist = GaussianMixture(th.zeros(2, 1), th.tensor([[[0.3, -2.0]], [[0.1, 0.2]]]), th.full((2, 1, 2), 0.5))
    th.testing.assert_close(choose_actions(dist, _q_prefers_positive, "densest", _clip), th.tensor([[0.3, -1.0], [0.1, 0.2]]))


def test_unknown_mode_names_the_modes():
    with pytest.raises(ValueError, match="cwp_stochastic"):
        choose_actions(_two_components(2, (0.0, 0.0)), _q_prefers_positive, "greedy", _clip)


def test_predict_acts_by_the_models_mode_and_mode_overrides_it(env, dataset):
    model = CRR("MlpPolicy", env, dataset=dataset, batch_size=16, seed=0, acting_mode="cwp", policy_kwargs=TINY)
    obs = np.stack([env.observation_space.sample() for _ in range(8)])
    for mode in ACTING_MODES:
        actions, state = model.predict(obs, mode=mode)
        assert actions.shape == (8, 1) and state is None
    th.manual_seed(1)
    default, _ = model.predict(obs, deterministic=True)
    th.manual_seed(1)
    explicit, _ = model.predict(obs, mode="cwp")
    assert np.array_equal(default, explicit)
    model.acting_mode = "deterministic"
    assert model.policy.acting_mode == "deterministic"
    with pytest.raises(ValueError, match="acting mode"):
        model.acting_mode = "greedy"


def test_acting_mode_is_saved_with_the_model(env, dataset, tmp_path):
    model = CRR("MlpPolicy", env, dataset=dataset, batch_size=16, seed=0, acting_mode="cwp_stochastic", policy_kwargs=TINY)
    model.save(tmp_path / "model")
    loaded = CRR.load(tmp_path / "model")
    assert loaded.acting_mode == "cwp_stochastic" and loaded.policy.acting_mode == "cwp_stochastic"
    # load's keywords set it, as they set any attribute
    loaded = CRR.load(tmp_path / "model", acting_mode="deterministic")
    assert loaded.acting_mode == "deterministic" and loaded.policy.acting_mode == "deterministic"
    with pytest.raises(ValueError, match="read-only"):
        CRR.load(tmp_path / "model", discrete=True)


def test_the_default_acting_mode_is_cwp_for_box_actions(env, dataset):
    model = CRR("MlpPolicy", env, dataset=dataset, batch_size=16, seed=0, policy_kwargs=TINY)
    assert model.acting_mode == "cwp" and model.policy.acting_mode == "cwp"
