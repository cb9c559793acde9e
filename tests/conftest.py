"""Shared helpers: an independent numpy forward pass of one ensemble member, configs, Ray."""

import os

import numpy as np
import pytest

os.environ.setdefault("RAY_DEDUP_LOGS", "0")


def numpy_member_forward(ensemble_mlp, k, x, activation="relu"):
    """Member k of an `EnsembleMLP` evaluated with numpy from its weight slices."""
    acts = {"relu": lambda z: np.maximum(z, 0.0), "tanh": np.tanh}
    linears = [m for m in ensemble_mlp.net if hasattr(m, "weight")]
    h = np.asarray(x, dtype=np.float64)
    for i, lin in enumerate(linears):
        w = lin.weight.detach().cpu().numpy()[k].astype(np.float64)  # (in, out)
        b = lin.bias.detach().cpu().numpy()[k, 0].astype(np.float64)
        h = h @ w + b
        if i < len(linears) - 1:
            h = acts[activation](h)
    return h


def numpy_gaussian_logp(actions, mean, log_std):
    std = np.exp(log_std)
    return (-0.5 * ((actions - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


def small_depo_config(env="Pendulum-v1", k=3, batch=300, config_cls=None, **training):
    """A DEPO (or ``config_cls``) config that builds in a second: small nets, local env runner."""
    from rllib_depo import DEPOConfig

    kw = dict(num_policies=k, train_batch_size=batch, minibatch_size=batch, num_epochs=1)
    kw.update(training)
    return (
        (config_cls or DEPOConfig)()
        .environment(env)
        .env_runners(num_env_runners=0)
        .training(**kw)
        .rl_module(model_config={"fcnet_hiddens": [32, 32], "fcnet_activation": "relu"})
        .debugging(seed=0)
    )


@pytest.fixture(scope="session")
def ray_session():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    yield ray
    ray.shutdown()
