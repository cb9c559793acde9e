"""Exact resume: 3 iterations straight == 2 iterations, checkpoint, new process, 1 more.

Every run is its own Python process (its own Ray, its own random generators), the
way a user resumes: ``DEPO.from_checkpoint(path)`` in a new process. Hopper-v5
episodes span iterations, so the env's physics, TimeLimit counter, ``np_random``
and the in-progress episodes must come back along with the learner.
"""

import pickle
import sys
import textwrap

import numpy as np
import pytest
from conftest import CHILD_RESULTS, child_env, run_group
from ray.rllib.core import DEFAULT_MODULE_ID

pytestmark = pytest.mark.slow

pytest.importorskip("mujoco")

WORKER = textwrap.dedent(
    r'''
    import os, pickle, sys

    import numpy as np
    import ray
    import torch

    mode, out, ckpt = sys.argv[1], sys.argv[2], sys.argv[3]
    NUM_ENV_RUNNERS = int(os.environ.get("DEPO_TEST_ENV_RUNNERS", "0"))
    ray.init(num_cpus=1 + NUM_ENV_RUNNERS, include_dashboard=False, log_to_driver=False)

    from rllib_depo import DEPO, DEPOConfig

    if os.environ.get("DEPO_TEST_DISABLE_RESUME") == "1":
        # RLlib's own behaviour: nothing but model, optimizer, KL state and counters
        # comes back (RNGs reseeded from config.seed, new episodes).
        import rllib_depo.depo_learner
        from rllib_depo.env_runner import DEPOEnvRunner

        DEPOEnvRunner._set_resume_state = lambda self, resume: None
        rllib_depo.depo_learner.set_rng_state = lambda state: None


    def config():
        return (
            DEPOConfig()
            .environment("Hopper-v5")
            .env_runners(num_env_runners=NUM_ENV_RUNNERS)
            .training(num_policies=3, train_batch_size=600, minibatch_size=200, num_epochs=2)
            .rl_module(model_config={"fcnet_hiddens": [32, 32]})
            .debugging(seed=0)
        )


    def flatten(obj, prefix=""):
        """Nested state -> {"a/b/c": np.ndarray}; pickled blobs (RNG states) unpacked."""
        if isinstance(obj, bytes):
            obj = pickle.loads(obj)
        if isinstance(obj, dict):
            out = {}
            for key, value in obj.items():
                out.update(flatten(value, f"{prefix}{key}/"))
            return out
        if isinstance(obj, (list, tuple)):
            out = {}
            for i, value in enumerate(obj):
                out.update(flatten(value, f"{prefix}{i}/"))
            return out
        if isinstance(obj, torch.Tensor):
            obj = obj.detach().cpu().numpy()
        return {prefix.rstrip("/"): np.asarray(obj)}


    def dump(algo, results):
        learner = algo.learner_group.get_state()["learner"]

        def env_state(runner):
            sub_envs = runner.env.unwrapped.envs
            return {
                "qpos": np.stack([e.unwrapped.data.qpos for e in sub_envs]),
                "qvel": np.stack([e.unwrapped.data.qvel for e in sub_envs]),
                "elapsed_steps": np.array([e._elapsed_steps for e in sub_envs]),
                "ongoing_episode_returns": np.array([ep.get_return() for ep in runner._ongoing_episodes]),
            }

        group = algo.env_runner_group
        envs = group.foreach_env_runner(env_state, local_env_runner=NUM_ENV_RUNNERS == 0)
        envs = {key: np.stack([e[key] for e in envs]) for key in envs[0]}
        last = results[-1]
        runners = last["env_runners"]
        summary = {
            "training_iteration": last["training_iteration"],
            "num_env_steps_sampled_lifetime": runners["num_env_steps_sampled_lifetime"],
            "num_episodes_lifetime": runners.get("num_episodes_lifetime"),
            "episode_return_mean": runners.get("episode_return_mean"),
            "member_returns": [runners.get(f"member_{k}/episode_return_mean") for k in range(3)],
        }
        with open(out, "wb") as f:
            pickle.dump({"learner": flatten(learner), "envs": envs, "summary": summary}, f)


    if mode == "straight":
        algo = config().build_algo()
        results = [algo.train() for _ in range(3)]
        dump(algo, results)
    elif mode == "save":
        algo = config().build_algo()
        results = [algo.train() for _ in range(2)]
        algo.save_to_path(ckpt)
        dump(algo, results)
    else:
        algo = DEPO.from_checkpoint(ckpt)
        results = [algo.train()]
        dump(algo, results)
    algo.stop()
    ray.shutdown()
    '''
)


def run_worker(tmp_path, mode, name, num_env_runners, disable_resume=False):
    script = tmp_path / "resume_worker.py"
    script.write_text(CHILD_RESULTS + WORKER)
    out = tmp_path / f"{name}.pkl"
    env = child_env(OMP_NUM_THREADS="1", DEPO_TEST_ENV_RUNNERS=str(num_env_runners))
    if disable_resume:
        env["DEPO_TEST_DISABLE_RESUME"] = "1"
    code, stdout, stderr = run_group(
        [sys.executable, str(script), mode, str(out), str(tmp_path / "checkpoint")], 600, env=env
    )
    assert code == 0, f"{mode} failed:\n{stdout[-3000:]}\n{stderr[-6000:]}"
    with open(out, "rb") as f:
        return pickle.load(f), stderr


TIME_METRICS = ("timer", "throughput", "time", "_s/", "duration")


def max_difference(a, b, prefix=f"rl_module/{DEFAULT_MODULE_ID}/"):
    """Largest absolute difference between two dumps' module weights."""
    return max(
        float(np.max(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64))))
        for k in a
        if k.startswith(prefix)
    )


def assert_same(a, b):
    la, lb = a["learner"], b["learner"]
    assert set(la) == set(lb)
    # What is compared, so this test cannot pass by comparing nothing.
    module = f"rl_module/{DEFAULT_MODULE_ID}/"
    for part in ("actor.", "critic.", "dvn.", "target_actor.", "log_std"):
        assert any(k.startswith(module + part) for k in la), part
    assert sum(k.startswith("optimizer/") for k in la) > 20
    assert f"depo_kl_coeffs/{DEFAULT_MODULE_ID}" in la and any(
        k.startswith("depo_rng/") for k in la
    )
    mismatched = []
    for key in sorted(la):
        if key.startswith("metrics_logger/") and any(t in key for t in TIME_METRICS):
            continue  # Wall-clock timers and throughputs.
        x, y = la[key], lb[key]
        if x.dtype.kind == "f":
            same = x.shape == y.shape and np.allclose(x, y, rtol=1e-6, atol=1e-7)
        else:
            same = x.shape == y.shape and np.array_equal(x, y)
        if not same:
            mismatched.append(key)
    assert not mismatched, f"{len(mismatched)} learner state entries differ: {mismatched[:20]}"
    for key in a["envs"]:
        np.testing.assert_allclose(
            a["envs"][key], b["envs"][key], rtol=1e-6, atol=1e-7, err_msg=key
        )
    sa, sb = a["summary"], b["summary"]
    assert sa.keys() == sb.keys()
    for key in sa:
        np.testing.assert_allclose(
            np.asarray(sa[key], dtype=np.float64),
            np.asarray(sb[key], dtype=np.float64),
            rtol=1e-6,
            err_msg=key,
        )


def train_save_restore(tmp_path, num_env_runners):
    """(straight, saved, resumed, resumed process's log) dumps."""
    straight, _ = run_worker(tmp_path, "straight", "straight", num_env_runners)
    saved, _ = run_worker(tmp_path, "save", "saved", num_env_runners)
    resumed, log = run_worker(tmp_path, "restore", "resumed", num_env_runners)
    return straight, saved, resumed, log


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("resume")
    return (tmp_path,) + train_save_restore(tmp_path, num_env_runners=0)


def test_resume_in_new_process_repeats_uninterrupted_run(local_runs):
    _, straight, saved, resumed, log = local_runs
    assert "DEPO restore" not in log and "DEPO checkpoint" not in log  # no "cannot resume" warning
    # The run is not trivial: the weights moved in iteration 3, the KL
    # coefficients adapted, and every sub-env was mid-episode at the checkpoint.
    kl = f"depo_kl_coeffs/{DEFAULT_MODULE_ID}"
    assert not np.all(straight["learner"][kl] == 1.0)
    assert max_difference(saved["learner"], straight["learner"]) > 1e-4
    assert straight["summary"]["training_iteration"] == 3
    assert straight["summary"]["num_env_steps_sampled_lifetime"] >= 1800
    assert np.all(saved["envs"]["elapsed_steps"] > 0)
    assert_same(straight, resumed)


def test_resume_check_fails_without_resume_state(local_runs):
    """Control: RLlib's own restore (RNGs reseeded, new episodes) gives another iteration 3."""
    tmp_path, straight, _, _, _ = local_runs
    control, _ = run_worker(tmp_path, "restore", "control", 0, disable_resume=True)
    with pytest.raises(AssertionError):
        assert_same(straight, control)
    assert max_difference(straight["learner"], control["learner"]) > 1e-4


def test_resume_with_a_remote_env_runner(tmp_path):
    """RLlib checkpoints the local env runner only; DEPO adds the remote runners' states."""
    straight, _, resumed, _ = train_save_restore(tmp_path, num_env_runners=1)
    assert_same(straight, resumed)
