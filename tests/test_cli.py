"""The command line and the tuned examples: every file builds, the small one trains
through the CLI, evaluate/plot work on its real output, bad input is one message."""

import glob
import json
import math
import os
import re
import subprocess
import sys

import pytest
from conftest import checkpoint_dirs, kill_after_checkpoints, run_group

from rllib_depo.tools.cli import EXIT_USAGE, main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TUNED = os.path.join(ROOT, "tuned_examples")
SMALL = os.path.join(TUNED, "inverted-pendulum-depo.yaml")
MUJOCO_FILES = sorted(f for f in glob.glob(os.path.join(TUNED, "*.yaml")) if f != SMALL)
PAPER_FILES = [f for f in MUJOCO_FILES if f.endswith("-paper.yaml")]
DEFAULT_FILES = [f for f in MUJOCO_FILES if not f.endswith("-paper.yaml")]

# The paper's Table 6 (lr, lambda, SGD epochs per env), typed in from the paper.
TABLE6 = {
    "HalfCheetah": (3e-4, 0.95, 30),
    "Ant": (1e-4, 0.95, 20),
    "Walker2d": (2e-4, 1.0, 20),
    "Hopper": (1e-4, 1.0, 20),
    "Humanoid": (1e-4, 0.95, 20),
}


def run_cli(*args, timeout=600):
    """The CLI as a user runs it: a new process, its exit code, stdout and stderr."""
    return run_group([sys.executable, "-m", "rllib_depo", *args], timeout)


def test_there_is_a_depo_ppo_and_ippo_file_per_paper_env_in_both_sets():
    names = {os.path.basename(f) for f in MUJOCO_FILES}
    expected = {
        f"{env.lower()}-{kind}{suffix}.yaml"
        for env in TABLE6
        for kind in ("depo", "ppo", "ippo")
        for suffix in ("", "-paper")
    }
    assert names == expected


def test_tuned_examples_are_what_generate_py_writes(tmp_path):
    sys.path.insert(0, TUNED)
    try:
        import generate
    finally:
        sys.path.remove(TUNED)
    generate.write_all(str(tmp_path))
    for f in MUJOCO_FILES:
        with open(f) as a, open(tmp_path / os.path.basename(f)) as b:
            assert a.read() == b.read(), f"{f} was edited by hand; edit tuned_examples/generate.py"


@pytest.mark.parametrize("path", PAPER_FILES, ids=os.path.basename)
def test_mujoco_tuned_example_has_the_papers_settings_and_builds(ray_session, path):
    from rllib_depo.tools.tuned_examples import load_experiments, prepare

    ((name, spec),) = load_experiments(path).items()
    env = spec["env"].split("-")[0]
    lr, lam, epochs = TABLE6[env]
    with open(path) as f:
        header = f.read().split(f"{name}:")[0]
    assert "5e7 env steps" in header and ("Table 1" in header or "Fig. 1" in header)
    assert spec["stop"] == {"num_env_steps_sampled_lifetime": 50_000_000}
    exp = prepare(name, spec, path)
    # Build it as the file says, with the 10 + 1 env runners swapped for the local one.
    config = exp.trainable.get_default_config().update_from_dict(
        dict(exp.config, env=exp.env, num_env_runners=0, evaluation_num_env_runners=0)
    )
    assert (config.lr, config.lambda_, config.num_epochs) == (lr, lam, epochs)
    assert (config.train_batch_size, config.minibatch_size, config.gamma, config.grad_clip) == (
        10000,
        1024,
        0.99,
        10.0,
    )
    assert (
        config.num_envs_per_env_runner * config.rollout_fragment_length * 10 == 10000
    )  # Table 7: 10 workers x 200
    assert config.model_config["fcnet_hiddens"] == [256, 256]
    algo = config.build_algo()
    try:
        module = algo.get_module()
        if exp.run in ("DEPO", "IPPO"):
            assert module.num_policies == 5
            assert config.tau == 0.005
            if exp.run == "DEPO":  # the paper's mechanisms, as DEPOConfig.paper()
                paper = type(config).paper()
                for key in (
                    "kl_reference",
                    "bounded_diversity",
                    "grad_clip_scope",
                    "critic_on_shared_batch",
                    "use_diversity",
                    "observation_filter",
                ):
                    assert getattr(config, key) == getattr(paper, key), key
        else:
            assert exp.run == "PPO"
        weights = [p for p in module.parameters() if p.dim() >= 2]
        assert any(p.shape[-1] == 256 for p in weights)
    finally:
        algo.stop()


def test_depo_own_settings_are_the_defaults_ppo_has_no_setting_for():
    """Reference: RLlib's PPOConfig itself. DEPO's own settings are the keys of
    DEFAULT_TRAINING that PPOConfig has no attribute for, less the ensemble size."""
    from ray.rllib.algorithms.ppo import PPOConfig

    from rllib_depo.baselines import depo_own_settings
    from rllib_depo.depo import DEFAULT_TRAINING

    ppo = PPOConfig()
    expected = {k: v for k, v in DEFAULT_TRAINING.items() if not hasattr(ppo, k)}
    expected.pop("num_policies")
    assert depo_own_settings(DEFAULT_TRAINING) == expected
    assert "use_diversity" in expected and "lr" not in expected


@pytest.mark.parametrize("path", DEFAULT_FILES, ids=os.path.basename)
def test_default_tuned_example_holds_depos_defaults_for_all_three_algorithms(path):
    """The files hold DEPOConfig()'s defaults (DEPO) and the same shared settings, network
    and observation filter for PPO and IPPO, at the study's 1M-step budget."""
    from rllib_depo import DEPOConfig
    from rllib_depo.baselines import PPO_SETTINGS
    from rllib_depo.tools.tuned_examples import load_experiments, prepare

    ((name, spec),) = load_experiments(path).items()
    assert spec["stop"] == {"num_env_steps_sampled_lifetime": 1_000_000}
    exp = prepare(name, spec, path)
    config = exp.trainable.get_default_config().update_from_dict(dict(exp.config, env=exp.env))
    defaults = DEPOConfig()
    for key in PPO_SETTINGS:
        assert getattr(config, key) == getattr(defaults, key), key
    assert config.model_config["fcnet_hiddens"] == defaults.model_config["fcnet_hiddens"]
    if exp.run == "DEPO":
        for key, value in vars(defaults).items():
            if key in (
                "_is_frozen",
                "algo_class",
                "env",
                "num_env_runners",
                "evaluation_interval",
                "evaluation_duration",
                "evaluation_num_env_runners",
                "_model_config",
            ):
                continue
            if isinstance(value, (bool, int, float, str)):
                assert getattr(config, key) == value, key
    else:  # PPO and IPPO see through the same filter
        pipe = config.build_env_to_module_connector(spaces={"__env_single__": (gym_space(exp.env))})
        assert any(type(c).__name__ == "MeanStdFilter" for c in pipe.connectors), exp.run


def gym_space(env_id):
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """One iteration of the small tuned example through the CLI, in its own process."""
    storage = tmp_path_factory.mktemp("cli_results")
    code, out, err = run_cli(
        "train",
        "file",
        SMALL,
        "--stop",
        '{"training_iteration": 1}',
        "--storage-path",
        str(storage),
        "--num-cpus",
        "2",
    )
    return storage, code, out, err


def test_small_example_trains_through_the_cli(small_run):
    storage, code, out, err = small_run
    assert code == 0, err[-3000:]
    line = next(l for l in out.splitlines() if re.search(r"iter\s+1\b", l))
    # 2000 steps (RLlib may take up to one more vector step) and the best member's return;
    # no diversity column: the defaults train without the diversity regularisation.
    steps = int(re.search(r"env steps\s+(\d+)", line).group(1))
    assert 2000 <= steps < 2005 and "best member" in line and "diversity" not in line, line
    (trial,) = glob.glob(str(storage / "inverted-pendulum-depo" / "DEPO_*"))
    with open(os.path.join(trial, "result.json")) as f:
        results = [json.loads(l) for l in f if l.strip()]
    assert [r["training_iteration"] for r in results] == [1]
    assert results[0]["config"]["num_policies"] == 5 and results[0]["config"]["lr"] == 3e-4
    assert glob.glob(os.path.join(trial, "checkpoint_*", "rllib_checkpoint.json"))


def _checkpoint(small_run):
    storage = small_run[0]
    (ckpt,) = glob.glob(str(storage / "inverted-pendulum-depo" / "DEPO_*" / "checkpoint_*"))
    return ckpt


def test_evaluate_prints_finite_returns_for_every_policy(small_run):
    code, out, err = run_cli(
        "evaluate", _checkpoint(small_run), "--episodes", "2", "--aggregation", "all"
    )
    assert code == 0, err[-3000:]
    returns = dict(re.findall(r"^\s*(\S+): return (\S+) \+-", out, flags=re.M))
    assert set(returns) == {f"member_{k}" for k in range(5)} | {
        "ensemble",
        "median",
        "elite",
        "voting",
    }, out
    assert all(math.isfinite(float(v)) and float(v) > 0 for v in returns.values()), returns
    # The elite member is the best-scoring member (scored here: the checkpoint never evaluated).
    elite = int(re.search(r"elite (\d+)", out).group(1))
    members = [float(returns[f"member_{k}"]) for k in range(5)]
    assert members[elite] == max(members)
    assert float(returns["elite"]) == pytest.approx(members[elite])


def _can_render():
    code = "import gymnasium as g; e = g.make('InvertedPendulum-v5', render_mode='rgb_array'); e.reset(); assert e.render().any()"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return (
        subprocess.run([sys.executable, "-c", code], env=env, capture_output=True).returncode == 0
    )


def test_evaluate_one_member_and_write_a_gif(small_run, tmp_path):
    if not _can_render():
        pytest.skip("MuJoCo cannot render offscreen here (needs EGL or OSMesa)")
    gif = tmp_path / "episode.gif"
    code, out, err = run_cli(
        "evaluate", _checkpoint(small_run), "--episodes", "1", "--member", "2", "--video", str(gif)
    )
    assert code == 0, err[-3000:]
    assert re.search(r"member_2: return [0-9.]+", out), out
    from PIL import Image

    img = Image.open(gif)
    length = int(re.search(r"mean length (\d+)", out).group(1))
    assert img.n_frames >= 2 and img.size[0] > 0
    assert img.n_frames <= length + 1  # one frame per step (plus the reset) at most
    assert len(set(img.convert("L").getdata())) > 1  # not a blank frame


def test_plot_writes_a_png_from_the_cli_run(small_run, tmp_path):
    png = tmp_path / "curves.png"
    code, out, err = run_cli("plot", str(small_run[0] / "inverted-pendulum-depo"), "-o", str(png))
    assert code == 0, err[-3000:]
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_resume_continues_a_killed_training_run_from_its_checkpoint(tmp_path):
    args = [
        "train",
        "file",
        SMALL,
        "--storage-path",
        str(tmp_path),
        "--checkpoint-freq",
        "1",
        "--num-cpus",
        "1",
        "--stop",
        '{"training_iteration": 4}',
        "--config",
        '{"min_time_s_per_iteration": 2, "evaluation_interval": null}',
    ]
    exp_dir = tmp_path / "inverted-pendulum-depo"
    kill_after_checkpoints([sys.executable, "-m", "rllib_depo", *args], exp_dir, 2)
    killed_at = len(checkpoint_dirs(exp_dir))
    assert killed_at < 4
    code, out, err = run_cli(*args, "--resume", timeout=400)
    assert code == 0, err[-3000:]
    assert "Resuming inverted-pendulum-depo" in out
    assert re.search(r"iter\s+4\b", out), out  # progress lines after the restore too
    if "experiment state is unreadable" in out:
        # Killed while Tune wrote its state: said plainly, and the restart does not hang.
        assert "restarts every trial of this experiment from iteration 1" in out
        return
    trials = glob.glob(str(exp_dir / "DEPO_*"))
    if "is not in Tune's experiment state" in out:
        # Tune's state on disk predated the trial (its background sync was cut by the kill):
        # said plainly; the killed trial's folder and checkpoints are kept, a new one runs.
        note = next(l for l in out.splitlines() if "is not in Tune's experiment state" in l)
        (old,) = [t for t in trials if os.path.basename(t) in note]
        assert len(trials) == 2 and len(checkpoint_dirs(old)) == killed_at, trials
        (trial,) = [t for t in trials if t != old]
        with open(os.path.join(trial, "result.json")) as f:
            rows = [json.loads(l) for l in f if l.strip()]
        assert [r["training_iteration"] for r in rows] == [1, 2, 3, 4], rows
        return
    (trial,) = trials
    with open(os.path.join(trial, "result.json")) as f:
        rows = [json.loads(l) for l in f if l.strip()]
    restarts = [r["training_iteration"] for r in rows if r["iterations_since_restore"] == 1]
    if "restarts from iteration 1" in out:  # state saved before any checkpoint: said plainly
        assert restarts == [1, 1], restarts
    else:  # the trial went on from its checkpoint (iteration >= 2) up to 4
        assert restarts[0] == 1 and len(restarts) == 2 and restarts[1] >= 2, restarts
    assert rows[-1]["training_iteration"] == 4


def _copy_run(small_run, tmp_path):
    import shutil

    src = small_run[0] / "inverted-pendulum-depo"
    dst = tmp_path / "inverted-pendulum-depo"
    shutil.copytree(src, dst)
    return dst


def test_resume_says_which_checkpoint_a_trial_continues_from_when_tunes_state_is_stale(
    small_run, tmp_path
):
    """Tune's state saved before the newest checkpoint was registered: said, not silent."""
    from ray.tune.experiment.trial import Trial
    from ray.tune.utils.serialization import TuneFunctionEncoder

    from rllib_depo.tools.runner import check_resume_state

    exp_dir = _copy_run(small_run, tmp_path)
    assert check_resume_state(str(exp_dir)) == []  # a clean run: nothing to say
    (state_file,) = glob.glob(str(exp_dir / "experiment_state-*.json"))
    with open(state_file) as f:
        state = json.load(f)
    (trial_dir,) = glob.glob(str(exp_dir / "DEPO_*"))
    os.makedirs(os.path.join(trial_dir, "checkpoint_000001"))  # a newer complete checkpoint on disk
    for name in ("rllib_checkpoint.json", "algorithm_state.pkl"):
        open(os.path.join(trial_dir, "checkpoint_000001", name), "w").close()
    notes = check_resume_state(str(exp_dir))
    assert (
        len(notes) == 1
        and "continues from checkpoint_000000" in notes[0]
        and "checkpoint_000001" in notes[0]
    )
    # Tune's state registered no checkpoint at all: the trial restarts, and says so.
    trial_json, runtime = state["trial_data"][0]
    trial = Trial.from_json_state(trial_json, stub=True)
    trial.storage.current_checkpoint_index = -1
    state["trial_data"][0] = [trial.get_json_state()[0], runtime]
    with open(state_file, "w") as f:
        json.dump(state, f, cls=TuneFunctionEncoder)
    (note,) = check_resume_state(str(exp_dir))
    assert "restarts from iteration 1" in note
    # Tune's newest state predates the trial (Tune syncs it in the background; a kill can
    # leave the first one): Tune would start the trial again in a new folder, and says so.
    state["trial_data"] = []
    with open(state_file, "w") as f:
        json.dump(state, f, cls=TuneFunctionEncoder)
    (note,) = check_resume_state(str(exp_dir))
    name = os.path.basename(trial_dir)
    assert f"trial folder {name}" in note and "is not in Tune's experiment state" in note, note
    assert os.path.join(trial_dir, "checkpoint_000001") in note  # the newest, to continue from


@pytest.mark.slow
def test_resume_with_an_unreadable_tune_state_says_so_and_does_not_hang(small_run, tmp_path):
    import shutil

    from rllib_depo.tools.runner import check_resume_state

    exp_dir = _copy_run(small_run, tmp_path)
    (state_file,) = glob.glob(str(exp_dir / "experiment_state-*.json"))
    # An older readable state and an empty newest one: the empty one is moved aside.
    older = state_file.replace("experiment_state-", "experiment_state-0000-")
    shutil.copy(state_file, older)
    open(state_file, "w").close()
    notes = check_resume_state(str(exp_dir))
    assert "moved it aside" in notes[0] and os.path.exists(state_file + ".unreadable")
    # Nothing readable: Tune restarts the experiment, with the file's config, and says so.
    os.remove(older)
    os.replace(state_file + ".unreadable", state_file)
    code, out, err = run_cli(
        "train",
        "file",
        SMALL,
        "--stop",
        '{"training_iteration": 1}',
        "--storage-path",
        str(tmp_path),
        "--num-cpus",
        "2",
        "--resume",
        timeout=300,
    )
    assert code == 0, err[-3000:]
    assert "experiment state is unreadable" in out and "restarts every trial" in out, out
    assert re.search(r"iter\s+1\b", out), out


# ---- bad input: one message, exit status 2, before Ray starts -----------------


def _write(tmp_path, text, name="exp.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


GOOD = "exp:\n  env: Pendulum-v1\n  run: DEPO\n  stop: {training_iteration: 1}\n  config: {num_policies: 2, train_batch_size: 200, minibatch_size: 100}\n"


@pytest.mark.parametrize(
    "text, expected",
    [
        (
            GOOD.replace("num_policies", "num_polices"),
            ["unknown config key 'num_polices'", "Did you mean 'num_policies'", "exp.yaml"],
        ),
        (
            GOOD.replace("training_iteration", "training_iterations"),
            ["unknown stop key 'training_iterations'", "Did you mean 'training_iteration'"],
        ),
        (
            GOOD.replace(
                "stop: {training_iteration: 1}", "stop: {env_runners: {episode_reward_mean: 10}}"
            ),
            ["env_runners/episode_reward_mean", "env_runners/episode_return_mean"],
        ),
        (GOOD.replace("Pendulum-v1", "Hoper-v5"), ["env 'Hoper-v5' does not exist", "Hopper-v5"]),
        (
            GOOD.replace("run: DEPO", "run: DEPOO"),
            ["`run: DEPOO` is not a registered trainable", "Did you mean 'DEPO'"],
        ),
        (
            GOOD.replace("Pendulum-v1", "CartPole-v1"),
            ["continuous (Box) action space", "Discrete(2)"],
        ),
        (GOOD.replace("num_policies: 2", "num_policies: 0"), ["num_policies=0", "K >= 1"]),
        (
            GOOD.replace("num_policies: 2", "num_policies: 2, model: {fcnet_hiddens: [8]}"),
            ["'model'", "model_config"],
        ),
        (
            GOOD.replace("  run: DEPO\n", "  run: DEPO\n  confg: {}\n"),
            ["unknown key 'confg'", "Did you mean 'config'"],
        ),
        ("exp: [1, 2\n", ["is not valid YAML"]),
        ("- just a list\n", ["must map experiment names"]),
    ],
    ids=[
        "config-key",
        "stop-key",
        "nested-stop-key",
        "env",
        "run",
        "action-space",
        "K",
        "old-model-key",
        "experiment-key",
        "bad-yaml",
        "not-a-mapping",
    ],
)
def test_bad_tuned_example_is_one_clear_message(tmp_path, capsys, text, expected):
    assert main(["train", "file", _write(tmp_path, text)]) == EXIT_USAGE
    err = capsys.readouterr().err
    for piece in expected:
        assert piece in err, err
    assert err.startswith("rllib-depo train: error: ") and "Traceback" not in err


def test_config_overrides_merge_into_nested_mappings():
    from rllib_depo.tools.tuned_examples import load_experiments, prepare

    path = os.path.join(TUNED, "hopper-ppo-paper.yaml")
    ((name, spec),) = load_experiments(path).items()
    exp = prepare(
        name,
        spec,
        path,
        config_overrides={
            "model_config": {"fcnet_activation": "tanh"},
            "evaluation_config": {"explore": True},
        },
    )
    model = exp.config["_model_config"]
    assert model == {
        "fcnet_hiddens": [256, 256],
        "fcnet_activation": "tanh",
        "free_log_std": True,
        "vf_share_layers": False,
    }
    assert exp.config["evaluation_config"] == {"explore": True, "num_envs_per_env_runner": 1}


def test_old_style_aliases_and_nested_model_config_are_accepted(tmp_path):
    from rllib_depo.tools.tuned_examples import load_experiments, prepare

    text = GOOD.replace(
        "num_policies: 2",
        "num_policies: 2, num_workers: 0, lambda: 0.9, evaluation_config: {model_config: {fcnet_hiddens: [8]}}",
    )
    path = _write(tmp_path, text)
    ((name, spec),) = load_experiments(path).items()
    exp = prepare(name, spec, path)
    config = exp.trainable.get_default_config().update_from_dict(dict(exp.config, env=exp.env))
    assert config.num_env_runners == 0 and config.lambda_ == 0.9
    assert config.get_evaluation_config_object().model_config["fcnet_hiddens"] == [8]


def test_seed_samples_are_distinct_seeds_and_a_seed_search_conflicts(tmp_path, capsys):
    from rllib_depo.tools.tuned_examples import seeded_trials

    assert seeded_trials({"lr": 1.0}, 7, 3, "x") == (
        {"lr": 1.0, "seed": {"grid_search": [7, 8, 9]}},
        1,
    )
    assert seeded_trials({}, None, 3, "x") == ({}, 3)
    text = GOOD.replace("num_policies: 2", "num_policies: 2, seed: {grid_search: [0, 1]}")
    assert main(["train", "file", _write(tmp_path, text), "--num-samples", "2"]) == EXIT_USAGE
    assert "searches over `seed` already" in capsys.readouterr().err


def test_a_second_run_into_the_same_folder_is_refused(small_run, capsys):
    storage = str(small_run[0])
    assert main(["train", "file", SMALL, "--storage-path", storage]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--resume" in err


def test_unfinished_trials_are_those_that_met_no_stop_criterion():
    from types import SimpleNamespace as R

    from rllib_depo.tools.runner import unfinished

    grid = [
        R(
            error=None,
            metrics={"training_iteration": 4, "env_runners": {"episode_return_mean": 1.0}},
            path="/a/done",
        ),
        R(
            error=None,
            metrics={"training_iteration": 2, "env_runners": {"episode_return_mean": 900.0}},
            path="/a/solved",
        ),
        R(
            error=None,
            metrics={"training_iteration": 2, "env_runners": {"episode_return_mean": 1.0}},
            path="/a/stopped",
        ),
        R(error=RuntimeError("x"), metrics={"training_iteration": 1}, path="/a/failed"),
    ]
    stop = {"training_iteration": 4, "env_runners/episode_return_mean": 500}
    assert unfinished(grid, stop) == ["stopped"]
    assert unfinished(grid, {}) == []


def test_progress_line_best_member_skips_members_without_episodes(capsys):
    from types import SimpleNamespace

    from rllib_depo.tools.runner import ProgressPrinter

    def line(member_returns):
        runners = {f"member_{k}/episode_return_mean": v for k, v in enumerate(member_returns)}
        result = {
            "training_iteration": 3,
            "num_env_steps_sampled_lifetime": 600,
            "env_runners": runners,
        }
        ProgressPrinter().on_trial_result(3, [], SimpleNamespace(trial_id="t"), result)
        return capsys.readouterr().out

    # A member without a finished episode reports NaN; the best is 514 in any order.
    for order in ([math.nan, 514.0, 300.0], [514.0, math.nan, 300.0], [300.0, 514.0, math.nan]):
        assert re.search(r"best member\s+514\.0\b", line(order)), order
    assert re.search(r"best member\s+n/a", line([math.nan, math.nan]))
    assert "return      n/a" in line([1.0])  # no overall return key: n/a, not an error
    assert "ensemble" not in line([1.0])  # members only: no ensemble column


def test_progress_line_shows_the_ensembles_training_return(capsys):
    from types import SimpleNamespace

    from rllib_depo.tools.runner import ProgressPrinter

    runners = {"member_0/episode_return_mean": 10.0, "ensemble/episode_return_mean": 42.5}
    result = {"training_iteration": 1, "env_runners": runners}
    ProgressPrinter().on_trial_result(1, [], SimpleNamespace(trial_id="t"), result)
    assert re.search(r"ensemble\s+42\.5\b", capsys.readouterr().out)


def test_bad_command_line_values(tmp_path, capsys):
    good = _write(tmp_path, GOOD)
    assert main(["train", "file", str(tmp_path / "missing.yaml")]) == EXIT_USAGE
    assert "missing.yaml' does not exist" in capsys.readouterr().err
    assert main(["train", "file", good, "--config", '{"lr": 1e-3, "num_epoch": 3}']) == EXIT_USAGE
    assert "'num_epoch'" in capsys.readouterr().err
    assert main(["train", "file", good, "--stop", "not json ["]) == EXIT_USAGE
    assert "--stop" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "nope")]) == EXIT_USAGE
    assert "does not exist" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path)]) == EXIT_USAGE
    assert "not an RLlib algorithm checkpoint" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "nope"), "-o", str(tmp_path / "x.png")]) == EXIT_USAGE
    assert "nope" in capsys.readouterr().err


def test_checkpoint_of_another_algorithm_is_refused(ray_session, tmp_path, capsys):
    from ray.rllib.algorithms.dqn import DQNConfig

    algo = DQNConfig().environment("CartPole-v1").env_runners(num_env_runners=0).build_algo()
    try:
        path = algo.save_to_path(str(tmp_path / "dqn"))
    finally:
        algo.stop()
    assert main(["evaluate", path]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "checkpoint of DQN, not of DEPO, IPPO or PPO" in err


def test_errors_exit_2_without_traceback_in_a_real_process(tmp_path):
    code, out, err = run_cli("train", "file", _write(tmp_path, GOOD), "--config", '{"tua": 0.1}')
    assert code == EXIT_USAGE
    assert "Did you mean 'tau'" in err and "Traceback" not in err


def test_every_option_is_documented_in_help():
    import argparse

    from rllib_depo.tools.cli import build_parser

    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) == {"train", "evaluate", "plot", "export", "keys"}
    for name, parser in sub.choices.items():
        for action in parser._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help and len(action.help) > 10, (name, action.dest)
    code, out, _ = run_cli("evaluate", "--help", timeout=120)
    assert code == 0 and "--aggregation" in out and "MUJOCO_GL" in out


# ---- resources, the `rllib` name, keys, exit codes ------------------------------


def test_train_says_what_a_file_needs_against_what_ray_gets_before_starting(capsys):
    # 10 env runners, an evaluation runner, the driver
    path = os.path.join(TUNED, "hopper-depo-paper.yaml")
    assert main(["train", "file", path, "--num-cpus", "2"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "needs 12 CPU per trial" in err and "10 env runner(s)" in err and "has 2 CPU" in err, err
    assert '--config \'{"num_env_runners": 1' in err


def test_rllib_is_a_second_name_for_the_command(capsys):
    from rllib_depo.tools.cli import main as cli_main

    assert cli_main(["keys", "DEPO"], prog="rllib") == 0
    out = capsys.readouterr().out
    assert "num_policies: 5" in out and "kl_reference: 'behaviour'" in out
    assert cli_main(["evaluate", "/nonexistent/checkpoint"], prog="rllib") == EXIT_USAGE
    assert capsys.readouterr().err.startswith("rllib evaluate: error: ")
    import shutil

    script = shutil.which("rllib")
    if script:  # installed with the package (pip install .)
        code, out, err = run_group([script, "keys", "IPPO"], 300)
        assert code == 0 and "num_policies: 5" in out, err[-2000:]


def test_keys_lists_every_setting_once_with_its_default():
    code, out, err = run_cli("keys", "PPO", timeout=300)
    assert code == 0, err[-2000:]
    keys = [line.split(":", 1)[0] for line in out.splitlines() if ":" in line]
    assert len(keys) == len(set(keys)) and "lambda" in keys and "lambda_" not in keys
    assert "num_policies" not in keys  # PPO's own keys only


FAILING = """\
exp:
  env: tests.failing_env:FailingPendulum-v0
  run: DEPO
  stop: {training_iteration: 3}
  config: {num_policies: 2, num_env_runners: 0, train_batch_size: 200, minibatch_size: 100, num_epochs: 1}
"""


@pytest.mark.slow
def test_a_failing_trial_exits_with_status_1(tmp_path):
    code, out, err = run_cli(
        "train",
        "file",
        _write(tmp_path, FAILING),
        "--storage-path",
        str(tmp_path / "r"),
        "--num-cpus",
        "1",
        timeout=300,
    )
    assert code == 1, (out[-2000:], err[-2000:])
    assert "ERROR" in out and "the env failed on purpose" in out + err


@pytest.mark.slow
def test_ctrl_c_stops_the_run_and_exits_with_status_130(tmp_path):
    import signal
    import time

    from conftest import spawn

    args = [
        "train",
        "file",
        SMALL,
        "--storage-path",
        str(tmp_path),
        "--num-cpus",
        "1",
        "--stop",
        '{"training_iteration": 200}',
        "--config",
        '{"evaluation_interval": null}',
    ]
    proc = spawn([sys.executable, "-m", "rllib_depo", *args])
    lines = []
    try:
        deadline = time.time() + 240
        while time.time() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if re.search(r"iter\s+2\b", line):
                break
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, "".join(lines)[-3000:] + out[-3000:]
    assert "--resume" in out
