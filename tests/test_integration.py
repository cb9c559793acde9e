"""End to end on Ray: training on Hopper-v5, metrics, checkpoints, Tune, several learners."""

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
from conftest import small_depo_config
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
from ray.rllib.utils.numpy import convert_to_numpy

from rllib_depo import DEPO, DEPOConfig
from rllib_depo.callbacks import unwrap_module
from rllib_depo.names import (
    DIV_ADVANTAGES,
    DIV_VALUE_TARGETS,
    DIVERSITY_REWARD_MEAN,
    ENSEMBLE_EVAL,
    EPISODE_RETURN_MEAN,
    KL_COEFFS_STATE_KEY,
    MEMBER_LEARNER_METRICS,
    NUM_ENV_STEPS_SAMPLED_MEMBER,
    member_key,
)

K = 3


def hopper_config(num_env_runners=0, **training):
    # Diversity on (off by default) so every DEPO metric and state is exercised.
    kw = dict(
        num_policies=K, train_batch_size=600, minibatch_size=300, num_epochs=2, use_diversity=True
    )
    kw.update(training)
    return (
        DEPOConfig()
        .environment("Hopper-v5")
        .env_runners(num_env_runners=num_env_runners)
        .training(**kw)
        .rl_module(model_config={"fcnet_hiddens": [64, 64]})
        .debugging(seed=0)
    )


def finite(x):
    return isinstance(x, (int, float, np.floating, np.integer)) and math.isfinite(float(x))


DIVERSITY_ONLY = {
    "diversity_loss",
    "dvn_loss",
    "diversity_reward_mean",
    "objective_similarity",
    "dvn_grad_norm",
}


def check_result(result, k=K, evaluated=False, diversity=True):
    runners = result["env_runners"]
    assert finite(runners[EPISODE_RETURN_MEAN])
    for m in range(k):
        assert finite(runners[member_key(m, EPISODE_RETURN_MEAN)]), m
        assert runners[member_key(m, NUM_ENV_STEPS_SAMPLED_MEMBER)] > 0
    learner = result["learners"][DEFAULT_MODULE_ID]
    for m in range(k):
        for name in MEMBER_LEARNER_METRICS:
            if diversity or name not in DIVERSITY_ONLY:
                assert finite(learner[member_key(m, name)]), member_key(m, name)
            else:  # not computed, so not logged
                assert member_key(m, name) not in learner, member_key(m, name)
    if diversity:
        assert finite(learner[DIVERSITY_REWARD_MEAN]) and learner[DIVERSITY_REWARD_MEAN] >= 0
    else:
        assert DIVERSITY_REWARD_MEAN not in learner
    if evaluated:
        ev = result["evaluation"]
        for name in [ENSEMBLE_EVAL] + [f"member_{m}" for m in range(k)]:
            assert finite(ev[name][EPISODE_RETURN_MEAN]), name
        assert ev["env_runners"][EPISODE_RETURN_MEAN] == ev[ENSEMBLE_EVAL][EPISODE_RETURN_MEAN]


@pytest.mark.parametrize("num_env_runners", [0, 1])
def test_two_iterations_report_every_metric(ray_session, num_env_runners):
    config = hopper_config(num_env_runners).evaluation(
        evaluation_interval=2, evaluation_duration=2, evaluation_num_env_runners=0
    )
    algo = config.build_algo()
    try:
        check_result(algo.train())
        evaluated = algo.train()
        check_result(evaluated, evaluated=True)
        # Next iteration: RLlib's evaluation metrics hold the configured
        # aggregation's episodes only, not a mix of all members and modes.
        later = algo.train()["evaluation"]["env_runners"]
        assert later[EPISODE_RETURN_MEAN] == pytest.approx(
            evaluated["evaluation"][ENSEMBLE_EVAL][EPISODE_RETURN_MEAN]
        )
        # algo.evaluate() on demand, and the training routing is restored afterwards.
        ev = algo.evaluate()
        assert finite(ev[ENSEMBLE_EVAL][EPISODE_RETURN_MEAN])
        assert unwrap_module(algo.env_runner.module).policy_mode is None
    finally:
        algo.stop()


def learner_state(algo):
    return algo.learner_group.get_state()["learner"]


def assert_states_equal(a, b):
    ma, mb = a["rl_module"][DEFAULT_MODULE_ID], b["rl_module"][DEFAULT_MODULE_ID]
    assert set(ma) == set(mb) and any(k.startswith("target_actor") for k in ma)
    for key in ma:
        np.testing.assert_array_equal(ma[key], mb[key], err_msg=key)
    flat_a = [x for x in _flatten(a["optimizer"])]
    flat_b = [x for x in _flatten(b["optimizer"])]
    assert len(flat_a) == len(flat_b) > 10
    for x, y in zip(flat_a, flat_b):
        if x.dtype.kind in "fiub":
            np.testing.assert_array_equal(x, y)
        else:
            assert x.tolist() == y.tolist()
    np.testing.assert_array_equal(
        a[KL_COEFFS_STATE_KEY][DEFAULT_MODULE_ID], b[KL_COEFFS_STATE_KEY][DEFAULT_MODULE_ID]
    )


def _flatten(obj):
    if isinstance(obj, dict):
        for key in sorted(obj, key=str):
            yield from _flatten(obj[key])
    elif isinstance(obj, (list, tuple)):
        for x in obj:
            yield from _flatten(x)
    else:
        yield np.asarray(obj)


def test_checkpoint_round_trip_restores_everything(ray_session, tmp_path):
    algo = hopper_config(1).build_algo()
    try:
        algo.train()
        algo.train()
        state = learner_state(algo)
        # The KL coefficients moved away from their start, so restoring them is tested.
        assert not np.all(state[KL_COEFFS_STATE_KEY][DEFAULT_MODULE_ID] == 1.0)
        algo.save_to_path(str(tmp_path))
    finally:
        algo.stop()
    restored = DEPO.from_checkpoint(str(tmp_path))
    try:
        assert_states_equal(state, learner_state(restored))
        # Env runners act with the restored weights.
        runner_state = restored.env_runner_group.foreach_env_runner(
            lambda r: r.module.get_state(), local_env_runner=False
        )[0]
        for key, value in runner_state.items():
            np.testing.assert_array_equal(value, state["rl_module"][DEFAULT_MODULE_ID][key])
        check_result(restored.train())
    finally:
        restored.stop()


def test_checkpoint_keeps_fusion_beta_history_and_the_chosen_members(ray_session, tmp_path):
    """State with real content: the adaptive fusion's beta and diversity history, and the
    elite / median members chosen by an evaluation, through a DEPO checkpoint."""
    from rllib_depo.names import FUSION_STATE_KEY

    config = hopper_config(0).training(fusion="adaptive_bisector", fusion_beta=0.3, beta_window=5)
    algo = config.build_algo()
    try:
        for _ in range(3):
            algo.train()
        chosen = algo.set_selected_members([5.0, 9.0, 1.0])
        state = learner_state(algo)
        fusion = state[FUSION_STATE_KEY][DEFAULT_MODULE_ID]
        assert len(fusion["diversity_history"]) == 3 and not np.allclose(fusion["beta"], 0.3)
        algo.save_to_path(str(tmp_path))
    finally:
        algo.stop()
    restored = DEPO.from_checkpoint(str(tmp_path))
    try:
        again = learner_state(restored)[FUSION_STATE_KEY][DEFAULT_MODULE_ID]
        np.testing.assert_array_equal(again["beta"], fusion["beta"])
        for a, b in zip(again["diversity_history"], fusion["diversity_history"], strict=True):
            np.testing.assert_array_equal(a, b)
        module = restored.get_module()
        assert chosen == {"elite": 1, "median": 0}
        assert (int(module.elite_member), int(module.median_member)) == (1, 0)
        runner_module = unwrap_module(restored.env_runner.module)
        assert (int(runner_module.elite_member), int(runner_module.median_member)) == (1, 0)
    finally:
        restored.stop()


def test_tune_knows_depo_by_name_and_by_class(ray_session, tmp_path):
    from ray import tune

    config = hopper_config(0, train_batch_size=300, minibatch_size=300, num_epochs=1)
    analysis = tune.run(
        "DEPO",
        config=config.to_dict(),
        stop={"training_iteration": 1},
        storage_path=str(tmp_path),
        verbose=0,
    )
    assert analysis.trials[0].status == "TERMINATED"
    assert finite(analysis.trials[0].last_result["env_runners"][EPISODE_RETURN_MEAN])
    results = tune.Tuner(
        DEPO,
        param_space=config,
        run_config=tune.RunConfig(
            stop={"training_iteration": 1}, storage_path=str(tmp_path), verbose=0
        ),
    ).fit()
    assert results.num_errors == 0


def _fixed_batch(config):
    """A connector-made shared batch D and a second shard D' with other advantages but
    the same rows, masks and member counts (so mean over D u D' = average of the two)."""
    learner = (
        config.copy(copy_frozen=False)
        .learners(num_learners=0)
        .build_learner(env=gym.make("Hopper-v5"))
    )
    runner = SingleAgentEnvRunner(config=config)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    episodes = runner.sample(num_timesteps=config.train_batch_size)
    cols = learner._learner_connector(
        rl_module=learner.module, episodes=episodes, batch={}, shared_data={}
    )
    d1 = {k: convert_to_numpy(v) for k, v in cols[DEFAULT_MODULE_ID].items()}
    d2 = copy.deepcopy(d1)
    d2["advantages"] = -0.5 * d1["advantages"][::-1].copy()
    d2[DIV_ADVANTAGES] = 2.0 * d1[DIV_ADVANTAGES][::-1].copy()
    d2["value_targets"] = d1["value_targets"] + 1.0
    d2[DIV_VALUE_TARGETS] = d1[DIV_VALUE_TARGETS] * 0.5
    return learner, d1, d2


def _mab(cols):
    n = len(next(iter(cols.values())))
    return MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(cols)}, env_steps=n)


@pytest.mark.slow
def test_two_learners_average_gradients_before_fusion_and_stay_identical(ray_session):
    config = hopper_config(0, num_epochs=1, shuffle_batch_per_epoch=False)
    local, d1, d2 = _fixed_batch(config)
    n = len(d1["advantages"])
    union = {k: np.concatenate([d1[k], d2[k]]) for k in d1}
    group = (
        config.copy(copy_frozen=False)
        .learners(num_learners=2)
        .build_learner_group(env=gym.make("Hopper-v5"))
    )
    initial = convert_to_numpy(local.module[DEFAULT_MODULE_ID].unwrapped().get_state())
    try:
        group.set_state({"learner": local.get_state()})
        # One learner on D u D' versus two learners on D and D' (one minibatch each).
        local.update(
            batch=_mab(union), num_epochs=1, minibatch_size=2 * n, shuffle_batch_per_epoch=False
        )
        group.update(
            batches=[_mab(d1), _mab(d2)],
            num_epochs=1,
            minibatch_size=n,
            shuffle_batch_per_epoch=False,
        )
        remote = [
            r.get()
            for r in group.foreach_learner(
                lambda l: (
                    convert_to_numpy(l.module[DEFAULT_MODULE_ID].unwrapped().get_state()),
                    convert_to_numpy(l._get_optimizer_state()),
                )
            )
        ]
    finally:
        group.shutdown()
    ref_weights = convert_to_numpy(local.module[DEFAULT_MODULE_ID].unwrapped().get_state())
    ref_adam = list(_flatten(convert_to_numpy(local._get_optimizer_state())))
    (w0, a0), (w1, a1) = remote
    for key in ref_weights:
        np.testing.assert_array_equal(w0[key], w1[key], err_msg=key)  # learners stay identical
    flat0 = list(_flatten(a0))
    assert len(flat0) == len(ref_adam)
    # Adam's first moment after one step is 0.1 * the applied (fused, clipped) gradient.
    numeric = [(x, y) for x, y in zip(flat0, ref_adam) if x.dtype.kind == "f" and x.size > 1]
    assert len(numeric) > 10
    for x, y in numeric:
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-9)
    # Adam's first step moves each weight by lr * g / (|g| + eps), about lr * sign(g),
    # whatever |g| is: the steps must agree entry by entry (a step taken with one
    # learner's gradient alone, or with fusion before averaging, flips the sign of a
    # good share of them, a 2 * lr difference). Entries whose gradient is ~0 may
    # differ by float noise.
    lr = config.lr
    agree = total = 0
    for key in ref_weights:
        if key.startswith("target_actor") or key in ("elite_member", "median_member"):
            continue
        step_two, step_one = w0[key] - initial[key], ref_weights[key] - initial[key]
        assert np.abs(step_one).max() > 0.5 * lr, key  # the reference moved
        agree += int((np.abs(step_two - step_one) < 0.05 * lr).sum())
        total += step_one.size
    assert agree >= 0.995 * total, (agree, total)


def test_elite_and_median_come_from_member_returns_everywhere(ray_session):
    algo = hopper_config(1).build_algo()
    try:
        chosen = algo.set_selected_members([3.0, float("nan"), 7.0])
        assert chosen == {"elite": 2, "median": 0}
        learner_module = algo.learner_group._learner.module[DEFAULT_MODULE_ID].unwrapped()
        assert (learner_module.elite_member.item(), learner_module.median_member.item()) == (2, 0)
        remote = algo.env_runner_group.foreach_env_runner(
            lambda r: (int(r.module.elite_member), int(r.module.median_member)),
            local_env_runner=False,
        )
        assert remote == [(2, 0)]
        with pytest.raises(ValueError, match="need 3 member returns"):
            algo.set_selected_members([1.0, 2.0])
    finally:
        algo.stop()


def test_ippo_trains_evaluates_members_and_aggregations_and_restores(ray_session, tmp_path):
    from rllib_depo import IPPO, IPPOConfig

    config = (
        IPPOConfig()
        .environment("Hopper-v5")
        .env_runners(num_env_runners=0)
        .training(num_policies=K, train_batch_size=600, minibatch_size=300, num_epochs=2)
        .rl_module(model_config={"fcnet_hiddens": [32, 32]})
        .evaluation(
            evaluation_interval=1,
            evaluation_duration=2,
            evaluation_policies=["members", "ensemble", "median", "elite", "voting"],
        )
    )
    algo = config.build_algo()
    try:
        result = algo.train()
        check_result(result, evaluated=True, diversity=False)
        for name in ("median", "elite", "voting"):
            assert finite(result["evaluation"][name][EPISODE_RETURN_MEAN])
        algo.save_to_path(str(tmp_path))
        state = learner_state(algo)
    finally:
        algo.stop()
    restored = IPPO.from_checkpoint(str(tmp_path))
    try:
        assert isinstance(restored, IPPO)
        assert_states_equal(state, learner_state(restored))
    finally:
        restored.stop()


def test_ppo_baseline_uses_the_same_networks_and_settings(ray_session):
    from ray.rllib.algorithms.ppo import PPO

    from rllib_depo import ppo_config_like

    depo = hopper_config(0, lr=3e-4, lambda_=0.95)
    ppo = ppo_config_like(depo)
    for name in (
        "lr",
        "lambda_",
        "gamma",
        "train_batch_size",
        "minibatch_size",
        "num_epochs",
        "kl_coeff",
        "grad_clip",
        "vf_clip_param",
        "clip_param",
    ):
        assert getattr(ppo, name) == getattr(depo, name), name
    assert ppo.model_config["fcnet_hiddens"] == [64, 64] and ppo.model_config["free_log_std"]
    assert ppo.num_envs_per_env_runner == depo.num_envs_per_env_runner
    algo = ppo.build_algo()
    try:
        assert isinstance(algo, PPO)
        assert finite(algo.train()["env_runners"][EPISODE_RETURN_MEAN])
    finally:
        algo.stop()


def test_evaluation_runs_one_env_copy_per_runner_unless_set():
    """RLlib keeps the first N episodes that finish: with K env copies per evaluation
    runner, short episodes would be over-represented in every score."""
    from rllib_depo import ppo_config_like

    config = small_depo_config(k=3).evaluation(evaluation_interval=1)
    assert config.num_envs_per_env_runner == 3
    assert config.get_evaluation_config_object().num_envs_per_env_runner == 1
    assert ppo_config_like(config).get_evaluation_config_object().num_envs_per_env_runner == 1
    config.evaluation(evaluation_config={"num_envs_per_env_runner": 2, "explore": False})
    assert config.get_evaluation_config_object().num_envs_per_env_runner == 2
    assert ppo_config_like(config).get_evaluation_config_object().num_envs_per_env_runner == 2
