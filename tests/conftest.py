"""Shared helpers: an independent numpy forward pass of one ensemble member, configs, Ray."""

import glob
import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

os.environ.setdefault("RAY_DEDUP_LOGS", "0")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# A child process that builds an Algorithm outside Tune would make an empty
# ~/ray_results/<time> folder (see `_algorithm_logs_outside_home`); such a child runs this
# first, and `child_env` names the suite's temporary folder for it.
CHILD_RESULTS = (
    "import os as _os\n"
    "import ray.tune.trainable.trainable as _trainable\n"
    "_trainable.DEFAULT_STORAGE_PATH = _os.environ.get("
    "'DEPO_TEST_RAY_RESULTS', _trainable.DEFAULT_STORAGE_PATH)\n"
)


def child_env(**extra):
    """Environment of a child Python process: this repo importable, logs quiet, no cluster
    address, and the suite's folder for Algorithm logs (`CHILD_RESULTS`)."""
    import ray.tune.trainable.trainable as trainable

    env = dict(os.environ)
    env["DEPO_TEST_RAY_RESULTS"] = trainable.DEFAULT_STORAGE_PATH
    env["PYTHONPATH"] = os.pathsep.join(p for p in (REPO, env.get("PYTHONPATH")) if p)
    env.setdefault("RAY_DEDUP_LOGS", "0")
    env.pop("RAY_ADDRESS", None)
    env.update(extra)
    return env


def spawn(cmd, **env):
    """Starts ``cmd`` in its own process group (so a test can kill it and its Ray),
    output (stdout + stderr) captured as text."""
    return subprocess.Popen(
        cmd,
        env=child_env(**env),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def run_group(cmd, timeout, env=None, cwd=REPO):
    """Runs ``cmd`` in its own process group and returns (exit code, stdout, stderr).

    Past ``timeout`` the whole group (the process and its Ray) is killed, not only the
    direct child as ``subprocess.run(timeout=...)`` does, and the test fails with the
    output so far.
    """
    proc = subprocess.Popen(
        cmd,
        env=env if env is not None else child_env(),
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(
            f"{cmd[:4]}... ran past {timeout} s and was killed:\n{out[-3000:]}\n{err[-3000:]}"
        )
    return proc.returncode, out, err


def checkpoint_dirs(exp_dir):
    """Every checkpoint_* folder below a Tune experiment folder."""
    found = []
    for root, dirs, _ in os.walk(exp_dir):
        found += [os.path.join(root, d) for d in dirs if d.startswith("checkpoint_")]
    return found


def tune_state_checkpoint_index(exp_dir):
    """The lowest checkpoint index that Tune's newest experiment state on disk registers
    for its trials (-1: none, or no trial, or the file is being written)."""
    from ray.tune.experiment.trial import Trial

    states = sorted(glob.glob(os.path.join(exp_dir, "experiment_state-*.json")))
    try:
        with open(states[-1]) as f:
            trial_data = json.load(f)["trial_data"]
        indices = [
            Trial.from_json_state(t, stub=True).storage.current_checkpoint_index
            for t, _ in trial_data
        ]
    except Exception:  # no state yet, or one Tune is writing
        return -1
    return min(indices, default=-1)


def kill_after_checkpoints(cmd, exp_dir, n, timeout=300, known_to_tune=False, **env):
    """Runs ``cmd`` (own process group) until ``exp_dir`` holds ``n`` checkpoints, then
    SIGKILLs the group (driver and its Ray) as a crash would; returns its output.

    Tune's experiment state is saved on every step (TUNE_GLOBAL_CHECKPOINT_S=0), but
    Tune copies it to storage in the background, so the state on disk can lag the
    checkpoints (even predate the trial). ``known_to_tune``: also wait until the state
    on disk registers the ``n``-th checkpoint, so the restore can continue from it.
    """
    proc = spawn(cmd, TUNE_GLOBAL_CHECKPOINT_S="0", **env)

    def waiting():
        if len(checkpoint_dirs(exp_dir)) < n:
            return True
        return known_to_tune and tune_state_checkpoint_index(exp_dir) < n - 1

    try:
        deadline = time.time() + timeout
        while waiting() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        still_running = proc.poll() is None
        found = len(checkpoint_dirs(exp_dir))
        registered = tune_state_checkpoint_index(exp_dir) + 1
        time.sleep(0.5)  # let Tune record the checkpoint in its experiment state
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
    assert still_running, "the run ended before it could be interrupted:\n" + out[-5000:]
    assert found >= n, f"no {n} checkpoints within {timeout} s:\n" + out[-5000:]
    assert registered >= n or not known_to_tune, (
        f"Tune's state on disk registered {registered} of {found} checkpoints within {timeout} s"
    )
    return out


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


def numpy_kl_rule(coeff, kl, target):
    """PPO's adaptive KL rule by hand (RLlib's `_update_module_kl_coeff`): x1.5 where
    ``kl`` > 2 ``target``, x0.5 where ``kl`` < ``target`` / 2, else unchanged;
    elementwise over members."""
    kl = np.asarray(kl)
    return coeff * np.where(kl > 2 * target, 1.5, np.where(kl < target / 2, 0.5, 1.0))


def numpy_gae(rewards, values, next_values, gamma, lam):
    """GAE along one trajectory; ``next_values[t]`` = v(s_{t+1}) (0 after termination)."""
    adv, running = np.zeros(len(rewards)), 0.0
    for t in reversed(range(len(rewards))):
        running = rewards[t] + gamma * next_values[t] - values[t] + gamma * lam * running
        adv[t] = running
    return adv


def module_of(learner):
    """The DEPO RLModule of a learner (unwrapped)."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    return learner.module[DEFAULT_MODULE_ID].unwrapped()


def connector_batch(learner, episodes):
    """The learner connector's batch of ``episodes`` (copied), as tensors."""
    import copy

    import torch
    from ray.rllib.core import DEFAULT_MODULE_ID

    out = learner._learner_connector(
        rl_module=learner.module, episodes=copy.deepcopy(episodes), batch={}, shared_data={}
    )[DEFAULT_MODULE_ID]
    return {k: torch.as_tensor(v) for k, v in out.items()}


def loss_and_stats(learner, batch):
    """DEPO's loss on ``batch`` and the per-member statistics it logged (numpy)."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    module = module_of(learner)
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)
    learner._depo_iteration.clear()
    loss = learner.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID, config=config, batch=batch, fwd_out=module.forward_train(batch)
    )
    learner._depo_minibatch.clear()
    stats = {
        n: v.double().numpy() for n, v in learner._depo_iteration[DEFAULT_MODULE_ID].sums.items()
    }
    return float(loss), stats


def small_depo_config(env="Pendulum-v1", k=3, batch=300, config_cls=None, **training):
    """A DEPO (or ``config_cls``) config that builds in a second: small nets, local env runner.

    DEPO's configs start from the paper's mechanisms (diversity on, each critic on its
    member's rows, the KL coefficient adapted on the penalty's KL against a constant
    kl_target, one gradient clip per member, no observation filter), which most unit
    tests check against their references; a test that needs the defaults passes them."""
    from rllib_depo import DEPOConfig

    kw = dict(num_policies=k, train_batch_size=batch, minibatch_size=batch, num_epochs=1)
    observation_filter = training.pop("observation_filter", "NoFilter")
    if config_cls is None:
        kw.update(
            use_diversity=True,
            critic_on_shared_batch=False,
            kl_adaptation="penalty",
            kl_target_schedule=None,
            grad_clip_scope="member",
        )
    kw.update(training)
    return (
        (config_cls or DEPOConfig)()
        .environment(env)
        .env_runners(num_env_runners=0, observation_filter=observation_filter)
        .training(**kw)
        .rl_module(model_config={"fcnet_hiddens": [32, 32], "fcnet_activation": "relu"})
        .debugging(seed=0)
    )


@pytest.fixture(autouse=True, scope="session")
def _algorithm_logs_outside_home(tmp_path_factory):
    """A Trainable built outside Tune (every ``build_algo()`` and ``from_checkpoint()``)
    makes a folder ``DEFAULT_STORAGE_PATH/<time>`` (Ray Tune's ``Trainable._setup_logdir``),
    i.e. a new folder in the user's ~/ray_results; the suite's go to a temporary folder
    instead, in this process and (``child_env``, ``CHILD_RESULTS``) in its children."""
    import ray.tune.trainable.trainable as trainable

    saved = trainable.DEFAULT_STORAGE_PATH
    trainable.DEFAULT_STORAGE_PATH = str(tmp_path_factory.mktemp("ray_results"))
    yield
    trainable.DEFAULT_STORAGE_PATH = saved


@pytest.fixture(scope="session")
def ray_session():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    yield ray
    ray.shutdown()
