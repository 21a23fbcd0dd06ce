"""Mixed precision in the train step: bf16 networks, float32 weights, optimiser state and losses; fp32 where unsupported."""

import numpy as np
import pytest
import torch as th
from conftest import TINY, BoxEnv, make_dataset
from stable_baselines3.common.logger import configure

from sb3_crr import ABM, BCQ, CRR, D4PG, precision

needs_bf16 = pytest.mark.skipif(not precision.cpu_has_bf16_units(), reason="this CPU has no bfloat16 matrix units")


def make_model(prec="fp32", seed=0, **kwargs):
    kwargs.setdefault("policy_kwargs", dict(TINY, n_atoms=11, v_max=10.0, n_components=3))
    model = CRR(
        "MlpPolicy",
        BoxEnv(obs_dim=3, action_dim=2),
        dataset=make_dataset(obs_dim=3, action_dim=2),
        batch_size=64,
        learning_rate=1e-3,
        seed=seed,
        precision=prec,
        **kwargs,
    )
    model.set_logger(configure(None, []))
    return model


@needs_bf16
@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
def test_bf16_runs_the_layers_in_bfloat16_and_keeps_heads_weights_and_adam_state_in_float32():
    model = make_model("bf16")
    seen = {}

    def record(name, dtype_of):
        def hook(module, inputs, output):
            seen.setdefault(name, dtype_of(output))  # the first call: a step of the online networks

        return hook

    model.critic.q_networks[0][0].net[0].register_forward_hook(record("layer", lambda out: out.dtype))
    head = model.critic.head

    def recorded_head(features, actions):
        logits = head(features, actions)
        seen.setdefault("critic_logits", logits.dtype)
        return logits

    model.critic.head = recorded_head
    model.actor.register_forward_hook(record("mixture", lambda out: (out.logits.dtype, out.means.dtype)))
    model.learn(3)
    assert seen == {"layer": th.bfloat16, "critic_logits": th.float32, "mixture": (th.float32, th.float32)}
    assert all(p.dtype == th.float32 for p in model.policy.parameters())
    state = model.critic.optimizer.state_dict()["state"]
    assert state and all(s["exp_avg"].dtype == th.float32 for s in state.values())


@needs_bf16
@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
def test_bf16_trains_with_finite_losses():
    model = make_model("bf16")
    model.learn(30)
    assert th.isfinite(model._stats_sum).all()
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


@needs_bf16
@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
def test_bf16_step_is_close_to_the_fp32_step():
    full, half = make_model("fp32"), make_model("bf16")
    before = [p.clone() for p in full.policy.parameters()]
    indices = th.arange(0, 200, 3)
    noise = full._draw_noise(len(indices))
    with precision.autocast(full.device, full._amp_dtype):
        stats_full = full._train_on(indices, noise)
    with precision.autocast(half.device, half._amp_dtype):
        stats_half = half._train_on(indices, noise)
    th.testing.assert_close(stats_half, stats_full, rtol=2e-2, atol=2e-2)  # bf16 keeps 8 bits of mantissa
    step_full = [p - q for p, q in zip(full.policy.parameters(), before)]
    step_half = [p - q for p, q in zip(half.policy.parameters(), before)]
    cosine = th.nn.functional.cosine_similarity(
        th.cat([s.flatten() for s in step_full]), th.cat([s.flatten() for s in step_half]), 0
    )
    assert cosine > 0.95
    assert max(s.abs().max() for s in step_full) > 1e-4  # the step moved the parameters: the comparison is not vacuous


def test_precision_without_hardware_support_warns_and_trains_in_fp32(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    with pytest.warns(UserWarning, match="precision='bf16' is not used: this CPU has no bfloat16"):
        model = make_model("bf16", policy_kwargs=dict(TINY, n_atoms=1))
    assert model._amp_dtype is None
    model.learn(2)


@needs_bf16
@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
def test_bf16_matmul_keeps_float32_tensors_and_computes_the_products_in_bfloat16_during_the_step_only():
    before = th.backends.mkldnn.matmul.fp32_precision
    full, fast = make_model("fp32"), make_model("bf16-matmul")
    seen = []
    layer = fast.critic.q_networks[0][0].net[0]
    layer.register_forward_hook(lambda module, args, out: seen.append((out.dtype, th.backends.mkldnn.matmul.fp32_precision)))
    indices = th.arange(0, 200, 3)
    noise = full._draw_noise(len(indices))
    stats_full = full._train_on(indices, noise)
    with precision.fp32_matmul_math(fast._matmul_math):
        stats_fast = fast._train_on(indices, noise)
    assert seen and all(entry == (th.float32, "bf16") for entry in seen)
    th.testing.assert_close(stats_fast, stats_full, rtol=2e-2, atol=2e-2)  # bf16 products, float32 sums
    assert not th.equal(stats_fast, stats_full)  # the products did change precision
    fast.learn(3)
    assert th.backends.mkldnn.matmul.fp32_precision == before  # torch's setting is left as it was
    assert all(p.dtype == th.float32 for p in fast.policy.parameters()) and th.isfinite(fast._stats_sum).all()


def test_bf16_matmul_without_hardware_support_warns_and_trains_in_fp32(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    with pytest.warns(UserWarning, match="precision='bf16-matmul' is not used: this CPU has no bfloat16"):
        model = make_model("bf16-matmul", policy_kwargs=dict(TINY, n_atoms=1))
    assert model._amp_dtype is None and model._matmul_math is None
    model.learn(2)


def test_fp16_is_for_cuda_and_warns_on_cpu():
    with pytest.warns(UserWarning, match="fp16 is for CUDA devices"):
        model = make_model("fp16", policy_kwargs=dict(TINY, n_atoms=1))
    assert model._amp_dtype is None and model._grad_scaler is None


def test_unknown_precision_names_the_choices():
    with pytest.raises(ValueError, match=r"precision must be one of \['fp32', 'bf16', 'fp16', 'bf16-matmul'\]"):
        make_model("half")


@pytest.mark.parametrize("filter_", ["exp", "bc"])
def test_gradient_scaling_of_the_fp16_path_leaves_the_update_unchanged(filter_):
    """The scaler's path in ``_optimize`` (scale, unscale before clipping, step) gives the unscaled update."""
    plain, scaled = (make_model(max_grad_norm=0.5, filter=filter_, policy_kwargs=dict(TINY, n_atoms=1)) for _ in range(2))
    scaled._grad_scaler = th.amp.GradScaler("cpu", init_scale=1024.0)
    indices = th.arange(0, 200, 3)
    noise = plain._draw_noise(len(indices))
    plain._train_on(indices, noise)
    scaled._train_on(indices, noise)
    for p, q in zip(plain.policy.parameters(), scaled.policy.parameters()):
        th.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
def test_precision_is_saved_with_the_model(tmp_path, recwarn):
    model = make_model("bf16")
    model.save(tmp_path / "model.zip")
    loaded = CRR.load(tmp_path / "model.zip", dataset=make_dataset(obs_dim=3, action_dim=2))
    assert loaded.precision == "bf16"
    assert loaded._amp_dtype == model._amp_dtype
    obs = np.zeros((4, 3), np.float32)
    np.testing.assert_allclose(loaded.predict(obs, mode="deterministic")[0], model.predict(obs, mode="deterministic")[0])


@needs_bf16
@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
@pytest.mark.parametrize(
    "make",
    [
        pytest.param(lambda **kw: D4PG("MlpPolicy", **kw), id="D4PG"),
        pytest.param(lambda **kw: ABM("MlpPolicy", **kw), id="ABM"),
        pytest.param(lambda **kw: BCQ("MlpPolicy", **kw), id="BCQ"),
        pytest.param(lambda **kw: CRR("MlpLstmPolicy", sequence_length=8, **kw), id="recurrent-CRR"),
    ],
)
def test_every_offline_algorithm_trains_in_bf16_with_finite_losses(make):
    dataset = make_dataset(obs_dim=3, action_dim=2)
    env = BoxEnv(obs_dim=3, action_dim=2)
    model = make(env=env, dataset=dataset, batch_size=16, seed=0, precision="bf16", policy_kwargs=dict(net_arch=[32, 32]))
    model.set_logger(configure(None, []))
    model.learn(5)
    assert model._amp_dtype is th.bfloat16
    assert th.isfinite(model._stats_sum).all()
    assert all(th.isfinite(p).all() and p.dtype == th.float32 for p in model.policy.parameters())
