"""DEPO learns: InvertedPendulum-v5 within 60k env steps (about a minute here), with its
default settings, in fp32 and under bf16 autocast (the learning A/B of the precision
setting: both must reach the same threshold in the same budget).

Threshold: the Eq. 6 ensemble's deterministic evaluation return reaches 500
(the maximum is 1000). The same check shows the threshold means something: the
untrained ensemble and the trained one with its action means sign-flipped both
score far below it.
"""

import pytest
import torch

from rllib_depo import DEPOConfig
from rllib_depo.callbacks import unwrap_module
from rllib_depo.names import ENSEMBLE_EVAL, EPISODE_RETURN_MEAN
from rllib_depo.torch import depo_torch_learner

pytestmark = pytest.mark.slow

THRESHOLD = 500.0
MAX_ITERATIONS = 30  # x 2000 env steps


def ensemble_return(algo):
    return algo.evaluate()[ENSEMBLE_EVAL][EPISODE_RETURN_MEAN]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_depo_ensemble_learns_inverted_pendulum(ray_session, monkeypatch, precision):
    if precision == "bf16":
        if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            pytest.skip("this torch build cannot run bf16 matmuls on the CPU")
        # Also on CPUs without bf16 instructions, which the learner refuses outside
        # tests (emulated bf16 is slower than fp32): the learner runs in this process
        # and emulation rounds to bf16 as the hardware does.
        monkeypatch.setattr(depo_torch_learner, "native_bf16_cpu", lambda: True)
    config = (
        DEPOConfig()
        .environment("InvertedPendulum-v5")
        .env_runners(num_env_runners=0)
        .training(
            num_policies=5,
            train_batch_size=2000,
            minibatch_size=128,
            num_epochs=10,
            lr=3e-4,
            lambda_=0.95,
        )
        .rl_module(model_config={"fcnet_hiddens": [64, 64]})
        .learners(learner_precision=precision)
        .evaluation(evaluation_duration=5, evaluation_num_env_runners=0)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        untrained = ensemble_return(algo)
        assert untrained < THRESHOLD / 10
        history = []
        for i in range(MAX_ITERATIONS):
            algo.train()
            if (i + 1) % 5 == 0:
                history.append(ensemble_return(algo))
                if history[-1] >= THRESHOLD:
                    break
        print(
            f"{precision}: untrained {untrained:.1f}; ensemble returns every 5 iterations: {history}"
        )
        assert history[-1] >= THRESHOLD, history

        # Sign-flip the trained members' action means on the evaluation env
        # runners (weights are not re-sent: the learner's version did not change).
        def flip(env_runner):
            last = [m for m in unwrap_module(env_runner.module).actor.net if hasattr(m, "weight")][
                -1
            ]
            with torch.no_grad():
                last.weight.neg_()
                last.bias.neg_()

        if algo.eval_env_runner_group is None:  # evaluate() then uses the training runner
            flip(algo.env_runner)
        else:
            algo.eval_env_runner_group.foreach_env_runner(flip)
        flipped = ensemble_return(algo)
        print(f"sign-flipped {flipped:.1f}")
        assert flipped < THRESHOLD / 5
    finally:
        algo.stop()
