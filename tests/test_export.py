"""`rllib-depo export`: the exported model's actions are the ones RLlib sends to env.step.

The reference is recorded inside the env itself (a wrapper logs every raw observation it
returns and every action it receives) while the checkpoint acts deterministically
through RLlib's own pipelines (observation filter, module, unsquashing). The exported
ONNX / TorchScript model, run without Ray on those raw observations, must give the
same actions.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.tune.registry import register_env

from rllib_depo import DEPOConfig, ppo_config_like
from rllib_depo.tools.evaluation import CheckpointPolicy
from rllib_depo.tools.export import export

ENV = "RecordingPendulum"
RECORD = []  # (raw observation before the action, action received)


class Recording(gym.Wrapper):
    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._last = obs
        return obs, info

    def step(self, action):
        RECORD.append(
            (np.asarray(self._last, dtype=np.float32), np.asarray(action, dtype=np.float32))
        )
        obs, *rest = self.env.step(action)
        self._last = obs
        return (obs, *rest)


register_env(ENV, lambda cfg: Recording(gym.make("Pendulum-v1")))


def _config(**training):
    return (
        DEPOConfig()
        .environment(ENV)
        .env_runners(num_env_runners=0, observation_filter="MeanStdFilter")
        .training(
            num_policies=3, train_batch_size=300, minibatch_size=150, num_epochs=2, **training
        )
        .rl_module(model_config={"fcnet_hiddens": [16, 16]})
        .debugging(seed=0)
    )


@pytest.fixture(scope="module")
def checkpoints(ray_session, tmp_path_factory):
    out = {}
    for name, config in (
        ("depo", _config()),
        ("bounded", _config(bounded_diversity=True)),
        ("ppo", ppo_config_like(_config())),
    ):
        algo = config.build_algo()
        try:
            algo.train()
            out[name] = algo.save_to_path(str(tmp_path_factory.mktemp(name)))
        finally:
            algo.stop()
    return out


def _reference(checkpoint, **policy):
    """Raw observations and the actions RLlib's deterministic evaluation sent to the env."""
    RECORD.clear()
    loaded = CheckpointPolicy(checkpoint, seed=123)
    try:
        loaded.run(1, **policy)
    finally:
        loaded.close()
    obs, act = map(np.stack, zip(*RECORD))
    return obs, act


@pytest.mark.parametrize(
    "name, policy",
    [
        ("depo", {}),
        ("depo", {"member": 1}),
        ("depo", {"aggregation": "voting"}),
        ("bounded", {}),
        ("ppo", {}),
    ],
)
def test_onnx_model_gives_the_checkpoints_env_actions(checkpoints, tmp_path, name, policy):
    import onnxruntime

    obs, expected = _reference(checkpoints[name], **policy)
    path = str(tmp_path / "policy.onnx")
    export(checkpoints[name], path, **policy)
    session = onnxruntime.InferenceSession(path)
    (got,) = session.run(["action"], {"obs": obs})
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)
    # The actions are not trivially the same everywhere (the policy is really used).
    assert np.ptp(expected) > 1e-3


def test_torchscript_model_gives_the_same_actions(checkpoints, tmp_path):
    obs, expected = _reference(checkpoints["depo"])
    path = str(tmp_path / "policy.pt")
    export(checkpoints["depo"], path)
    model = torch.jit.load(path)
    with torch.no_grad():
        got = model(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_export_path_must_name_a_format(checkpoints, tmp_path):
    from rllib_depo.tools.errors import UserInputError

    with pytest.raises(UserInputError, match="must end in .onnx"):
        export(checkpoints["depo"], str(tmp_path / "policy.bin"))
