"""``learner_precision="bf16"``: bf16 autocast for the learner's networks, fp32 elsewhere.

The reference is the same learner in fp32 on the same weights and batch. bf16 keeps
8 of fp32's 24 mantissa bits, so every matmul input is rounded by up to 2^-9
(0.2%) relative; oneDNN accumulates in fp32. Rounding errors of that size, spread
over thousands of rows, leave each member's gradient direction almost unchanged:
measured cosines were >= 0.9979 (256x256 networks, 2000 Hopper rows) and >= 0.9998
(64x64). The tests assert > 0.99, which a real fault (a wrong sign, a loss computed
in bf16 and losing the ratio's precision, a member's gradient mixed with another's)
would not reach.
"""

import copy

import gymnasium as gym
import pytest
import torch
from conftest import small_depo_config
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

from rllib_depo import DEPOConfig, ppo_config_like
from rllib_depo.names import MEANS
from rllib_depo.torch import depo_torch_learner
from rllib_depo.torch.depo_torch_learner import check_precision, native_bf16_cpu

ENV = "Hopper-v5"
K = 3


@pytest.fixture
def bf16_cpu(monkeypatch):
    """bf16 on this CPU even without bf16 instructions: these tests check numbers, and
    oneDNN's emulation rounds to bf16 as the hardware does (only slower, which is why
    the learner refuses it outside tests: see test_native_bf16_is_read_from_the_cpu_flags)."""
    if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        pytest.skip("this torch build cannot run bf16 matmuls on the CPU")
    monkeypatch.setattr(depo_torch_learner, "native_bf16_cpu", lambda: True)


def _learner(precision, hidden=64):
    cfg = (
        small_depo_config(env=ENV, k=K, batch=1000)
        .learners(learner_precision=precision)
        .rl_module(model_config={"fcnet_hiddens": [hidden, hidden], "fcnet_activation": "relu"})
    )
    return cfg.build_learner(env=gym.make(ENV)), cfg


@pytest.fixture(scope="module")
def episodes():
    learner, cfg = _learner("fp32")
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    return runner.sample(num_timesteps=1000)


def _gradients(learner, episodes):
    """Per-member flattened task and diversity gradients of the actor, and the forward output."""
    batch = learner._learner_connector(
        rl_module=learner.module, episodes=copy.deepcopy(episodes), batch={}, shared_data={}
    )[DEFAULT_MODULE_ID]
    batch = {k: torch.as_tensor(v) for k, v in batch.items()}
    module = learner.module[DEFAULT_MODULE_ID].unwrapped()
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)
    with learner._autocast():
        fwd = module.forward_train(batch)
        task = learner.compute_loss_for_module(
            module_id=DEFAULT_MODULE_ID, config=config, batch=batch, fwd_out=fwd
        )
    div = learner._depo_minibatch.pop(DEFAULT_MODULE_ID).div_loss
    actor = list(module.actor.parameters()) + [module.log_std]
    g_t = torch.cat(
        [g.reshape(K, -1) for g in torch.autograd.grad(task, actor, retain_graph=True)], 1
    )
    g_d = torch.cat([g.reshape(K, -1) for g in torch.autograd.grad(div, actor)], 1)
    return g_t.double(), g_d.double(), fwd, task


@pytest.mark.parametrize("hidden", [64, 256])
def test_bf16_gradients_point_where_fp32_gradients_point(bf16_cpu, episodes, hidden):
    fp32, _ = _learner("fp32", hidden)
    bf16, _ = _learner("bf16", hidden)
    bf16.module.set_state(fp32.module.get_state())
    a_t, a_d, a_fwd, a_loss = _gradients(fp32, episodes)
    b_t, b_d, b_fwd, b_loss = _gradients(bf16, episodes)
    # Autocast is on for bf16 (network outputs in bf16), off for fp32; the loss is fp32.
    assert a_fwd[MEANS].dtype == torch.float32 and b_fwd[MEANS].dtype == torch.bfloat16
    assert b_loss.dtype == torch.float32

    def cos(x, y):
        return (x * y).sum(1) / (x.norm(dim=1) * y.norm(dim=1))

    assert (cos(a_t, b_t) > 0.99).all(), cos(a_t, b_t)
    assert (cos(a_d, b_d) > 0.99).all(), cos(a_d, b_d)
    # Not identical: bf16 really rounded something.
    assert not torch.equal(a_t, b_t)


def test_bf16_updates_keep_fp32_weights_and_optimizer_state(bf16_cpu, episodes):
    learner, _ = _learner("bf16")
    learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=500)
    module = learner.module[DEFAULT_MODULE_ID].unwrapped()
    assert all(p.dtype == torch.float32 for p in module.parameters())
    for optim in learner._named_optimizers.values():
        for state in optim.state.values():
            assert all(
                v.dtype == torch.float32
                for v in state.values()
                if torch.is_tensor(v) and v.dim() > 0
            )


def test_precision_setting_is_checked():
    with pytest.raises(ValueError, match="learner_precision='fp16' is unknown"):
        DEPOConfig().environment(ENV).learners(learner_precision="fp16").validate()
    with pytest.raises(ValueError, match="not supported on device meta"):
        check_precision("bf16", torch.device("meta"))
    assert check_precision("fp32", torch.device("cpu")) is None
    # RLlib's PPO baseline stays RLlib's (fp32).
    ppo = ppo_config_like(DEPOConfig().environment(ENV).learners(learner_precision="bf16"))
    assert not hasattr(ppo, "learner_precision")


# /proc/cpuinfo lines of three CPUs (abridged): a Sapphire Rapids Xeon (AMX), an AVX512
# Xeon without AVX512-BF16 (where oneDNN emulates bf16, 3x slower than fp32), Graviton3.
SAPPHIRE_RAPIDS = (
    "flags\t\t: fpu sse avx2 avx512f avx512bw avx512_vnni avx512_bf16 amx_bf16 amx_tile\n"
)
AVX512_ONLY = (
    "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512dq avx512cd avx512bw avx512vl\n"
)
GRAVITON3 = "Features\t: fp asimd atomics sve svebf16 i8mm bf16 rng\n"


def test_native_bf16_is_read_from_the_cpu_flags(monkeypatch):
    assert native_bf16_cpu(SAPPHIRE_RAPIDS) and native_bf16_cpu(GRAVITON3)
    assert not native_bf16_cpu(AVX512_ONLY)
    assert not native_bf16_cpu("") and not native_bf16_cpu("flags\t: svebf16\n")
    # Without the instructions the learner refuses bf16 before training, saying why.
    monkeypatch.setattr(depo_torch_learner, "native_bf16_cpu", lambda: False)
    with pytest.raises(ValueError, match="no bf16 matrix instructions.*learner_precision='fp32'"):
        check_precision("bf16", torch.device("cpu"))
    with pytest.raises(ValueError, match="no bf16 matrix instructions"):
        _learner("bf16")
    # ... and, with the learner in this process, when the config is validated (before
    # any env runner starts).
    with pytest.raises(ValueError, match="no bf16 matrix instructions"):
        DEPOConfig().environment(ENV).learners(learner_precision="bf16").validate()
