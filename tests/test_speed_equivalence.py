"""
The optimised train step computes what the paper says (its sections 2-3), checked against a plain reference.

The reference is ``benchmarks.reference_crr``, written from the paper, not from ``sb3_crr``: transitions read straight
from the dataset's arrays, the C51 projection atom by atom, the mixture's density from ``torch.distributions``, two
separate backward passes and torch's for-loop Adam. Only the policy's random draws are shared: they are recorded from
the step and handed to the reference.
"""

import copy
import math

import pytest
import torch as th
from conftest import BoxEnv, make_dataset
from stable_baselines3.common.logger import configure
from torch import distributions as D
from torch import nn

from benchmarks import reference_crr
from sb3_crr import CRR
from sb3_crr.distributions import GaussianMixture

GAMMA, BETA, MAX_WEIGHT, M, LR = 0.99, 1.0, 20.0, 4, 1e-3
TOLERANCE = dict(rtol=1e-5, atol=1e-5)


class MixtureHeads(nn.Module):
    """The reference's view of an ``sb3_crr`` actor: its mixture's logits, means and stds (same parameters)."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, obs: th.Tensor) -> reference_crr.Heads:
        pi = self.actor(obs)
        return pi.logits, pi.means, pi.stds


def reference_of(policy, filter_, advantage, max_grad_norm):
    """The reference CRR on the policy's own networks (raw Q networks, no ``sb3_crr`` code path) and settings."""
    critic = policy.critic
    assert not any(True for _ in critic.features_extractor.parameters())  # the Q networks hold all of the critic
    nets = reference_crr.Networks(
        MixtureHeads(policy.actor), critic.q_networks, MixtureHeads(policy.actor_target), policy.critic_target.q_networks
    )
    config = reference_crr.Hyperparameters(
        gamma=GAMMA,
        beta=BETA,
        max_weight=MAX_WEIGHT,
        n_action_samples=M,
        filter=filter_,
        advantage=advantage,
        learning_rate=LR,
        max_grad_norm=max_grad_norm,
        action_low=policy.action_low,
        action_high=policy.action_high,
        v_min=float(critic.support[0]),
        v_max=float(critic.support[-1]),
    )
    return reference_crr.ReferenceCRR(nets, config, foreach=False)


VARIANTS = [
    pytest.param(dict(n_atoms=1, n_components=1), "exp", "mean", None, id="scalar-gaussian-exp-mean"),
    pytest.param(dict(n_atoms=1, n_components=3), "binary", "max", None, id="scalar-mixture-binary-max"),
    pytest.param(dict(n_atoms=21, v_min=0.0, v_max=10.0, n_components=1), "exp", "mean", None, id="categorical-exp"),
    pytest.param(dict(n_atoms=21, v_min=0.0, v_max=10.0, n_components=3), "binary", "max", None, id="categorical-binary"),
    pytest.param(dict(n_atoms=11, v_min=0.0, v_max=10.0, n_critics=2), "exp", "max", 0.5, id="ensemble-clipped"),
    pytest.param(dict(n_atoms=1, n_critics=2, n_components=1), "binary", "mean", 0.5, id="scalar-ensemble-clipped"),
]


# v_max = 10 is below the values the rewards imply, on purpose: the projection's clipping at the top is compared too
@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
@pytest.mark.parametrize("policy_kwargs, filter_, advantage, max_grad_norm", VARIANTS)
def test_optimised_step_matches_the_plain_reference(monkeypatch, policy_kwargs, filter_, advantage, max_grad_norm):
    dataset = make_dataset(n_episodes=4, length=50, obs_dim=3, action_dim=2)
    model = CRR(
        "MlpPolicy",
        BoxEnv(obs_dim=3, action_dim=2),
        dataset=dataset,
        batch_size=64,
        learning_rate=LR,
        gamma=GAMMA,
        filter=filter_,
        advantage=advantage,
        beta=BETA,
        max_weight=MAX_WEIGHT,
        n_action_samples=M,
        n_step=1,  # the reference's one-step TD
        max_grad_norm=max_grad_norm,
        normalize_observations=False,  # the reference trains on raw observations
        policy_kwargs=dict(net_arch=[32, 32], **policy_kwargs),
        seed=0,
    )
    model.set_logger(configure(None, []))
    indices = th.cat([th.arange(0, 200, 7), th.tensor([49, 99, 149, 199])])  # with terminal and truncated ends
    before = copy.deepcopy(model.policy)

    draws = []
    sample = GaussianMixture.sample

    def recording_sample(self, n, *args, **kwargs):
        draws.append(sample(self, n, *args, **kwargs))
        return draws[-1]

    monkeypatch.setattr(GaussianMixture, "sample", recording_sample)
    stats = model._train_on(indices)
    assert len(draws) == 2 and draws[0].shape == (1, len(indices), 2) and draws[1].shape == (M, len(indices), 2)

    reference = reference_of(before, filter_, advantage, max_grad_norm)
    batch = reference_crr.Transitions.from_dataset(dataset).batch(indices)
    critic_loss, actor_loss = reference_crr.losses(reference.nets, batch, reference.config, draws[0][0], draws[1])
    th.testing.assert_close(stats[0], critic_loss.detach(), **TOLERANCE)
    th.testing.assert_close(stats[1], actor_loss.detach(), **TOLERANCE)

    reference.update(critic_loss, actor_loss)
    for name in ("actor", "critic"):
        updated = dict(getattr(model.policy, name).named_parameters())
        for key, expected in getattr(before, name).named_parameters():
            th.testing.assert_close(updated[key], expected, **TOLERANCE, msg=lambda m, k=f"{name}.{key}": f"{k}: {m}")
    moved = max(
        (p - q).abs().max().item() for p, q in zip(model.policy.critic.parameters(), before.critic_target.parameters())
    )
    assert moved > 1e-4  # the step did change the parameters: the comparison is not vacuous


def test_filters_see_both_signs_on_the_fixed_batch():
    """Guard for the test above: with the exp filter clipped and the binary one both 0 and 1, all branches run."""
    dataset = make_dataset(n_episodes=4, length=50, obs_dim=3, action_dim=2)
    model = CRR(
        "MlpPolicy",
        BoxEnv(obs_dim=3, action_dim=2),
        dataset=dataset,
        filter="binary",
        advantage="mean",
        seed=0,
        policy_kwargs=dict(net_arch=[32, 32], n_atoms=1),
    )
    fraction = model._train_on(th.arange(200))[5].item()
    assert 0.0 < fraction < 1.0


def test_single_gaussian_samples_have_its_mean_and_std():
    means, stds = th.tensor([[[1.0, -2.0]]]), th.tensor([[[0.5, 2.0]]])
    samples = GaussianMixture(th.zeros(1, 1), means, stds).sample(200_000)  # (n, 1, 2)
    assert samples.shape == (200_000, 1, 2)
    th.testing.assert_close(samples.mean(dim=0), means[:, 0], atol=0.02, rtol=0)
    th.testing.assert_close(samples.std(dim=0), stds[:, 0], atol=0.02, rtol=0)
    assert math.isclose(
        float(GaussianMixture(th.zeros(1, 1), means, stds).log_prob(means[:, 0])),
        float(D.Normal(means[0, 0], stds[0, 0]).log_prob(means[0, 0]).sum()),
        rel_tol=1e-6,
    )
