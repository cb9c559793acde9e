"""Reliability: env-runner crashes, inf/NaN inputs, a two-node cluster, Tune restore,
several learners over several iterations, and bad inputs rejected before any work.

Subprocess tests start their own Ray (a two-node cluster, a Tune run that is
killed) in child processes, so they never clash with the session-wide
``ray_session`` of this process.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    CHILD_RESULTS,
    checkpoint_dirs,
    kill_after_checkpoints,
    small_depo_config,
    spawn,
)
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.env.env_runner_group import EnvRunnerGroup
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
from ray.rllib.utils.numpy import convert_to_numpy
from ray.tune.registry import register_env

from rllib_depo.names import (
    DIV_ADVANTAGES,
    MEMBER_INDEX_COLUMN,
    NUM_ENV_STEPS_SAMPLED_MEMBER,
    SKIPPED_UPDATES,
    member_key,
)

K = 3


def run_child(code, timeout, args=(), **env):
    """Runs ``code`` with ``args`` in a fresh interpreter (own process group); kills the
    group on timeout."""
    proc = spawn([sys.executable, "-c", textwrap.dedent(code), *map(str, args)], **env)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"child process timed out after {timeout}s; output:\n{out[-5000:]}")
    return proc.returncode, out


def tagged_json(out, tag):
    """The JSON after ``tag`` on the child's output line that starts with it."""
    lines = [line for line in out.splitlines() if line.startswith(tag)]
    assert lines, f"no {tag!r} line in the child's output:\n{out[-5000:]}"
    return json.loads(lines[-1][len(tag) :])


def learner_weights(algo):
    return convert_to_numpy(algo.learner_group.get_weights()[DEFAULT_MODULE_ID])


def assert_runner_has(runner_state, weights):
    """An (inference-only) env-runner module state equals the learner's on every shared key."""
    assert runner_state and set(runner_state) <= set(weights)
    for key, value in runner_state.items():
        np.testing.assert_array_equal(np.asarray(value), weights[key], err_msg=key)


def assert_member_shares(result, n, k=K):
    """Every member sampled its share: N/K steps, less at most a few autoreset steps."""
    runners = result["env_runners"]
    for m in range(k):
        got = runners[member_key(m, NUM_ENV_STEPS_SAMPLED_MEMBER)]
        assert 0.9 * n / k <= got <= n / k + 1, (m, got)


# ---- 1. Fault tolerance: a killed env runner ------------------------------------


@pytest.mark.slow
def test_killed_env_runner_is_restarted_with_learner_weights_and_member_routing(ray_session):
    # RLlib 2.61's defaults (restart_failed_env_runners=True, max 1000 restarts)
    # apply to DEPO unchanged: no DEPO-specific setting is needed.
    on_restore = []  # (learner weights, restored runners' states) when RLlib restores

    def recreated(*, algorithm, env_runner_group, env_runner_indices, is_evaluation, **kwargs):
        # Right after RLlib's restore sync, before the runner samples again. (The
        # config, with this function, travels to the env runners, which cannot
        # import this test module: refer to nothing of it.)
        from ray.rllib.core import DEFAULT_MODULE_ID
        from ray.rllib.utils.numpy import convert_to_numpy

        states = env_runner_group.foreach_env_runner(
            lambda r: convert_to_numpy(r.module.get_state()),
            remote_worker_ids=env_runner_indices,
            local_env_runner=False,
        )
        weights = convert_to_numpy(algorithm.learner_group.get_weights()[DEFAULT_MODULE_ID])
        on_restore.append((weights, states))

    config = (
        small_depo_config(k=K, batch=600)
        .env_runners(num_env_runners=2, num_cpus_per_env_runner=0.5)
        .rl_module(model_config={"fcnet_hiddens": [16, 16]})
        .callbacks(on_env_runners_recreated=recreated)
    )
    assert config.restart_failed_env_runners and not config.ignore_env_runner_failures
    algo = config.build_algo()
    try:
        assert_member_shares(algo.train(), 600)
        pids = algo.env_runner_group.foreach_env_runner(
            lambda r: os.getpid(), local_env_runner=False
        )
        assert len(set(pids)) == 2
        os.kill(pids[0], signal.SIGKILL)
        # The next iterations complete with the surviving runner; RLlib brings the
        # killed one back at the start of a later iteration.
        restarted = None
        for _ in range(6):
            result = algo.train()
            assert_member_shares(result, 600)
            if algo.env_runner_group.num_healthy_remote_workers() == 2:
                new_pids = algo.env_runner_group.foreach_env_runner(
                    lambda r: os.getpid(), local_env_runner=False
                )
                restarted = [p for p in new_pids if p not in pids]
                if restarted:
                    break
            time.sleep(0.5)
        assert restarted, "the killed env runner was not restarted"
        assert algo._counters["total_num_restored_workers"] >= 1
        # It samples its first batch with the learner's current weights.
        assert len(on_restore) == 1 and len(on_restore[0][1]) == 1
        assert_runner_has(on_restore[0][1][0], on_restore[0][0])
        assert_member_shares(algo.train(), 600)
        # The restarted runner acts with the learner's weights ...
        weights = learner_weights(algo)
        states = algo.env_runner_group.foreach_env_runner(
            lambda r: (os.getpid(), convert_to_numpy(r.module.get_state())), local_env_runner=False
        )
        assert restarted[0] in [pid for pid, _ in states]
        for _, state in states:
            assert_runner_has(state, weights)

        # ... and still routes sub-env j to member j mod K.
        def member_steps(runner):
            steps = np.zeros(K, dtype=int)
            for ep in runner.sample(num_timesteps=60, random_actions=False):
                ids = np.asarray(ep.get_extra_model_outputs(MEMBER_INDEX_COLUMN))
                assert (ids == ids[0]).all()
                steps[int(ids[0])] += len(ep)
            return os.getpid(), steps.tolist()

        per_runner = dict(
            algo.env_runner_group.foreach_env_runner(member_steps, local_env_runner=False)
        )
        assert per_runner[restarted[0]] == [20, 20, 20]
    finally:
        algo.stop()


# ---- 2. Non-finite values ------------------------------------------------------


class PoisonReward(gym.Wrapper):
    """Pendulum whose reward at step ``poison_at`` of each episode is ``value`` (off: None)."""

    def __init__(self, env, poison_at=None, value=float("inf")):
        super().__init__(env)
        self.poison_at, self.value, self.t = poison_at, value, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if self.poison_at is not None and self.t == self.poison_at:
            reward = self.value
        return obs, reward, terminated, truncated, info


register_env("DEPOPoisonPendulum", lambda ctx: PoisonReward(gym.make("Pendulum-v1")))


@pytest.mark.parametrize(
    "value, num_learners, kind",
    [(float("inf"), 0, "inf"), (float("nan"), 0, "NaN"), (float("-inf"), 1, "-inf")],
)
def test_non_finite_reward_stops_before_the_update_naming_member_and_quantity(
    ray_session, value, num_learners, kind
):
    algo = (
        small_depo_config(env="DEPOPoisonPendulum", k=K, batch=300)
        .learners(num_learners=num_learners)
        .build_algo()
    )
    try:
        # Sub-env 1 of the (local) env runner is member 1's: poison its 5th reward.
        sub_env = algo.env_runner.env.unwrapped.envs[1]
        sub_env.set_wrapper_attr("poison_at", 5)
        sub_env.set_wrapper_attr("value", value)
        before = learner_weights(algo)
        # With a remote learner RLlib re-raises the learner's error as a
        # RayTaskError(ValueError): the message reaches the user either way.
        with pytest.raises(ValueError) as info:
            algo.train()
        message = str(info.value)
        assert f"member 1's rewards contain {kind} at 1 of its" in message, message
        assert "first at timestep 4 of episode" in message
        assert "no update was made" in message and "ClipReward" in message
        assert "member 0" not in message and "member 2" not in message
        if num_learners == 0:
            after = learner_weights(algo)
            for key in before:
                assert np.isfinite(after[key]).all(), key
                np.testing.assert_array_equal(after[key], before[key], err_msg=key)
            assert_runner_has(convert_to_numpy(algo.env_runner.module.get_state()), after)
    finally:
        algo.stop()


def test_non_finite_observation_is_reported_by_the_connector():
    cfg = small_depo_config(k=K, batch=150)
    learner = cfg.build_learner(env=gym.make("Pendulum-v1"))
    runner = SingleAgentEnvRunner(config=cfg)
    episodes = runner.sample(num_timesteps=150)
    runner.stop()
    victim = next(
        ep
        for ep in episodes
        if int(ep.get_extra_model_outputs(MEMBER_INDEX_COLUMN, indices=0)) == 2
    )
    victim.observations[3][1] = float("nan")  # the observation at timestep 3
    with pytest.raises(ValueError, match="member 2's observations contain NaN at 1 of its") as info:
        learner._learner_connector(
            rl_module=learner.module, episodes=episodes, batch={}, shared_data={}
        )
    assert f"first at timestep {victim.t_started + 3} of episode {victim.id_}" in str(info.value)


def test_non_finite_gradient_skips_the_update_and_leaves_weights_unchanged():
    cfg = small_depo_config(k=K, batch=300)
    learner = cfg.build_learner(env=gym.make("Pendulum-v1"))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    episodes = runner.sample(num_timesteps=300)
    runner.stop()
    out = learner._learner_connector(
        rl_module=learner.module, episodes=episodes, batch={}, shared_data={}
    )
    cols = {k: convert_to_numpy(v) for k, v in out[DEFAULT_MODULE_ID].items()}
    n = len(cols[Postprocessing.ADVANTAGES])

    def update(columns):
        batch = MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(columns)}, env_steps=n)
        res = learner.update(
            batch=batch, num_epochs=1, minibatch_size=n, shuffle_batch_per_epoch=False
        )
        return convert_to_numpy(res)[DEFAULT_MODULE_ID]

    module = learner.module[DEFAULT_MODULE_ID].unwrapped()
    trained = lambda: {
        k: v.detach().clone()
        for k, v in module.state_dict().items()
        if not k.startswith("target_actor")
    }
    before = trained()
    adam_before = convert_to_numpy(learner._get_optimizer_state())
    poisoned = dict(cols)
    poisoned[Postprocessing.ADVANTAGES] = cols[Postprocessing.ADVANTAGES].copy()
    poisoned[Postprocessing.ADVANTAGES][7] = np.nan  # NaN task loss for every member (shared batch)
    stats = update(poisoned)
    assert stats[SKIPPED_UPDATES] > 0
    after = trained()
    for key in before:
        assert torch.equal(before[key], after[key]), key
    for x, y in zip(
        _leaves(adam_before), _leaves(convert_to_numpy(learner._get_optimizer_state()))
    ):
        np.testing.assert_array_equal(x, y)
    assert all(torch.isfinite(p).all() for p in module.state_dict().values())
    # A finite batch afterwards trains normally.
    assert update(cols)[SKIPPED_UPDATES] == 0
    assert any(not torch.equal(before[k], v) for k, v in trained().items())


def test_one_members_non_finite_gradient_skips_only_that_members_step():
    cfg = small_depo_config(k=K, batch=300)
    learner = cfg.build_learner(env=gym.make("Pendulum-v1"))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    episodes = runner.sample(num_timesteps=300)
    runner.stop()
    out = learner._learner_connector(
        rl_module=learner.module, episodes=episodes, batch={}, shared_data={}
    )
    cols = {k: convert_to_numpy(v) for k, v in out[DEFAULT_MODULE_ID].items()}
    n = len(cols[Postprocessing.ADVANTAGES])
    cols[DIV_ADVANTAGES] = cols[DIV_ADVANTAGES].copy()
    cols[DIV_ADVANTAGES][5, 1] = np.nan  # member 1's diversity gradient only
    module = learner.module[DEFAULT_MODULE_ID].unwrapped()
    before = {k: v.detach().clone() for k, v in module.named_parameters()}
    adam_before = {
        id(p): {k: v.clone() for k, v in st.items()}
        for p, st in learner.get_optimizer().state.items()
    }
    batch = MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(cols)}, env_steps=n)
    res = learner.update(batch=batch, num_epochs=1, minibatch_size=n, shuffle_batch_per_epoch=False)
    stats = convert_to_numpy(res)[DEFAULT_MODULE_ID]
    assert [stats[member_key(k, SKIPPED_UPDATES)] for k in range(K)] == [0, 1, 0]
    assert stats[SKIPPED_UPDATES] == 1
    for name, p in module.named_parameters():
        if name.startswith("target_actor"):
            continue
        assert torch.equal(p[1], before[name][1]), name  # member 1 untouched
        assert not torch.equal(p[0], before[name][0]) and not torch.equal(p[2], before[name][2]), (
            name
        )
        for key, value in learner.get_optimizer().state[p].items():
            if value.dim() > 0:
                old = adam_before.get(id(p), {}).get(key, torch.zeros_like(value))
                assert torch.equal(value[1], old[1]), (name, key)
    assert all(torch.isfinite(p).all() for p in module.parameters())


def _leaves(obj):
    if isinstance(obj, dict):
        for key in sorted(obj, key=str):
            yield from _leaves(obj[key])
    elif isinstance(obj, (list, tuple)):
        for x in obj:
            yield from _leaves(x)
    else:
        yield np.asarray(obj)


# ---- 3. A two-node Ray cluster on loopback -------------------------------------

# The driver, run as a user would: RAY_ADDRESS set, plain ray.init().
DRIVER = """
import json, os
import ray
ray.init()
from rllib_depo import DEPOConfig
config = (
    DEPOConfig()
    .environment("Pendulum-v1")
    .env_runners(num_env_runners=2)
    .training(num_policies=3, train_batch_size=600, minibatch_size=300, num_epochs=1)
    .rl_module(model_config={"fcnet_hiddens": [16, 16]})
)
algo = config.build_algo()
iterations = [algo.train()["training_iteration"] for _ in range(2)]
runner_nodes = algo.env_runner_group.foreach_env_runner(
    lambda r: ray.get_runtime_context().get_node_id(), local_env_runner=False
)
alive = [n["NodeID"] for n in ray.nodes() if n["Alive"]]
algo.stop()
print("DEPO_RESULT " + json.dumps({"iterations": iterations, "runner_nodes": runner_nodes, "alive": alive}))
"""

# Starts the cluster in its own process: Ray's test Cluster writes the head's
# address into <RAY_TMPDIR>/ray/ray_current_cluster, where any ray.init() on this
# machine would find it; a private RAY_TMPDIR keeps it from other Ray users.
CLUSTER = """
import os, subprocess, sys
from ray.cluster_utils import Cluster
cluster = Cluster(
    initialize_head=True,
    head_node_args={"num_cpus": 1, "include_dashboard": False},
    enable_token_auth=False,
)
try:
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    env = dict(os.environ, RAY_ADDRESS=cluster.address)
    driver = subprocess.run([sys.executable, "-c", sys.argv[1]], env=env, capture_output=True, text=True, timeout=400)
    print(driver.stdout[-20000:] + driver.stderr[-20000:])
    print("DRIVER_EXIT", driver.returncode)
finally:
    cluster.shutdown()
"""


@pytest.mark.timeout(600)
@pytest.mark.slow
def test_depo_trains_on_a_two_node_cluster_via_ray_address():
    # Unix socket paths are limited to ~107 characters: keep the temp dir short.
    ray_tmp = tempfile.mkdtemp(prefix="rdc", dir="/tmp")
    proc = spawn([sys.executable, "-c", CLUSTER, CHILD_RESULTS + DRIVER], RAY_TMPDIR=ray_tmp)
    try:
        out, _ = proc.communicate(timeout=500)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert "DRIVER_EXIT 0" in out, out[-8000:]
    result = tagged_json(out, "DEPO_RESULT ")
    assert result["iterations"] == [1, 2]
    assert len(result["alive"]) == 2
    # One env runner per node (each node has one CPU, each runner needs one).
    assert sorted(result["runner_nodes"]) == sorted(result["alive"]), result


# ---- 4. Tune: restore an interrupted trial -------------------------------------

TUNE_RUN = """
import sys
import ray
from ray import tune
import rllib_depo  # registers "DEPO" with Tune
from rllib_depo import DEPOConfig

ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
config = (
    DEPOConfig()
    .environment("Pendulum-v1")
    .env_runners(num_env_runners=0)
    .training(num_policies=3, train_batch_size=300, minibatch_size=300, num_epochs=1)
    .rl_module(model_config={"fcnet_hiddens": [16, 16]})
    .reporting(min_time_s_per_iteration=2)
)
tune.Tuner(
    "DEPO",
    param_space=config,
    run_config=tune.RunConfig(
        name="interrupted",
        storage_path=sys.argv[1],
        stop={"training_iteration": 4},
        checkpoint_config=tune.CheckpointConfig(checkpoint_frequency=1),
        verbose=0,
    ),
).fit()
print("TUNE_FINISHED")
"""


TUNE_RESTORE = """
import json
import sys
import ray
from ray import tune
import rllib_depo  # registers "DEPO" with Tune

ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
results = tune.Tuner.restore(sys.argv[1], trainable="DEPO", resume_unfinished=True, resume_errored=True).fit()
print("RESTORED" + json.dumps({
    "num_errors": results.num_errors,
    "training_iteration": results[0].metrics["training_iteration"],
    "path": results[0].path,
}))
"""


@pytest.mark.timeout(600)
@pytest.mark.slow
def test_tune_restores_an_interrupted_trial_from_its_checkpoint(tmp_path):
    # Both the interrupted run and the restore run in their own processes with
    # their own local Ray, as a user resuming after a crash would: the restore
    # must not wait on resources held by this process's session.
    exp_dir = tmp_path / "interrupted"
    out = kill_after_checkpoints(
        [sys.executable, "-c", TUNE_RUN, str(tmp_path)], exp_dir, 2, known_to_tune=True
    )
    assert "TUNE_FINISHED" not in out
    interrupted_at = len(checkpoint_dirs(exp_dir))
    assert interrupted_at < 4

    code, out = run_child(TUNE_RESTORE, 300, args=[exp_dir])
    assert code == 0, out[-5000:]
    restored = tagged_json(out, "RESTORED")
    assert restored["num_errors"] == 0
    assert restored["training_iteration"] == 4
    with open(os.path.join(restored["path"], "result.json")) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    resumed = [
        r for r in rows if r["iterations_since_restore"] == 1 and r["training_iteration"] > 1
    ]
    # The restored trial went on from a checkpoint (iteration >= 2), not from 1, and ran
    # each later iteration once. (The killed run's own rows may be cut short: Tune copies
    # result.json to storage in the background, and the kill can land mid-copy.)
    its = [(r["training_iteration"], r["iterations_since_restore"]) for r in rows]
    assert resumed and [r["training_iteration"] for r in rows].count(1) <= 1, its
    restore = max(i for i, r in enumerate(rows) if r["iterations_since_restore"] == 1)
    after = [r["training_iteration"] for r in rows[restore:]]
    assert after[0] >= 2 and after == list(range(after[0], 5)), its


# ---- 5. Two learners over several iterations -----------------------------------


@pytest.mark.timeout(300)
@pytest.mark.slow
def test_two_learners_stay_identical_and_env_runner_follows_over_iterations(ray_session):
    config = (
        # kl_target far below any KL an update makes: the adaptive rule must raise every
        # coefficient each iteration (the default target may leave them in its dead band).
        small_depo_config(k=K, batch=600, minibatch_size=150, num_epochs=2, kl_target=1e-6)
        .learners(num_learners=2, num_cpus_per_learner=1)
        .rl_module(model_config={"fcnet_hiddens": [16, 16]})
    )
    algo = config.build_algo()
    try:
        previous = None
        for it in range(3):
            algo.train()
            per_learner = [
                r.get()
                for r in algo.learner_group.foreach_learner(
                    lambda l: convert_to_numpy(l.module[DEFAULT_MODULE_ID].unwrapped().get_state())
                )
            ]
            assert len(per_learner) == 2
            w0, w1 = per_learner
            assert set(w0) == set(w1)
            for key in w0:
                np.testing.assert_array_equal(w0[key], w1[key], err_msg=f"iteration {it}: {key}")
            assert_runner_has(convert_to_numpy(algo.env_runner.module.get_state()), w0)
            # The KL coefficients agree too (adapted from learner-averaged KLs) ...
            coeffs = [
                r.get()
                for r in algo.learner_group.foreach_learner(
                    lambda l: convert_to_numpy(l.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID])
                )
            ]
            np.testing.assert_array_equal(
                coeffs[0], coeffs[1], err_msg=f"iteration {it}: KL coefficients"
            )
            if previous is not None:  # the learners did learn
                assert any(not np.array_equal(previous[k], w0[k]) for k in w0)
            previous = w0
        assert not np.allclose(coeffs[0], config.kl_coeff)  # ... and they moved
        # ... and both learners get them back from a checkpoint.
        path = algo.save_to_path()
    finally:
        algo.stop()
    restored = config.build_algo()
    try:
        restored.restore_from_path(path)
        again = [
            r.get()
            for r in restored.learner_group.foreach_learner(
                lambda l: convert_to_numpy(l.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID])
            )
        ]
        for c in again:
            np.testing.assert_array_equal(c, coeffs[0])
    finally:
        restored.stop()


# ---- 6. Bad inputs, rejected before any work -----------------------------------


@pytest.fixture
def no_actors(monkeypatch):
    """Fails the test if an EnvRunnerGroup (the first set of Ray actors) is created."""

    def refuse(self, *args, **kwargs):
        raise AssertionError("DEPO started env runners before rejecting the config")

    monkeypatch.setattr(EnvRunnerGroup, "__init__", refuse)


# Rows not already covered by tests/test_ablations.py (unknown aggregation and
# fusion names are tested there). Each: settings, (substrings naming the value, the fix).
CONFIG_ROWS = {
    "num_policies=0": (
        dict(k=0),
        ["num_policies=0 is invalid", "`.training(num_policies=K)` with an integer K >= 1"],
    ),
    "tau=0": (dict(tau=0.0), ["tau=0.0 is outside (0, 1]", "`.training(tau=...)` in (0, 1]"]),
    "tau=1.5": (dict(tau=1.5), ["tau=1.5 is outside (0, 1]", "`.training(tau=...)` in (0, 1]"]),
    "batch<K*fragment": (
        dict(batch=300, rollout_fragment_length=200),
        [
            "train batch 300 is smaller than num_policies (3) x rollout_fragment_length (200) = 600",
            "rollout_fragment_length='auto' or a larger train_batch_size",
        ],
    ),
    "batch<(K+E)*fragment": (
        dict(batch=700, rollout_fragment_length=200, num_ensemble_envs=1),
        [
            "train batch 700 is smaller than num_policies + num_ensemble_envs (3 + 1) x "
            "rollout_fragment_length (200) = 800",
        ],
    ),
}


def _config(settings, env="Pendulum-v1"):
    settings = dict(settings)
    k = settings.pop("k", K)
    batch = settings.pop("batch", 600)
    rfl = settings.pop("rollout_fragment_length", None)
    config = small_depo_config(env=env, k=k, batch=batch, **settings).env_runners(num_env_runners=2)
    if rfl is not None:
        config.env_runners(rollout_fragment_length=rfl)
    return config


@pytest.mark.parametrize("row", list(CONFIG_ROWS))
def test_bad_setting_is_rejected_by_validate_naming_value_and_fix(row, no_actors):
    settings, parts = CONFIG_ROWS[row]
    with pytest.raises(ValueError) as info:
        _config(settings).validate()
    for part in parts:
        assert part in str(info.value), (part, str(info.value))
    with pytest.raises(ValueError) as info:
        _config(settings).build_algo()
    assert parts[0] in str(info.value)


@pytest.mark.parametrize(
    "env, parts",
    [
        (
            "CartPole-v1",
            ["1-D continuous (Box) action space; got Discrete(2)", "Use a continuous-control env"],
        ),
        (
            "NoSuchEnv-v0",
            ["DEPO cannot create env 'NoSuchEnv-v0'", "register it with ray.tune.register_env"],
        ),
    ],
)
def test_bad_env_is_rejected_at_build_before_env_runners_start(env, parts, no_actors):
    with pytest.raises(ValueError) as info:
        _config({}, env=env).build_algo()
    for part in parts:
        assert part in str(info.value), (part, str(info.value))
