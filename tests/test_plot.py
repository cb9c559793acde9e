"""Learning-curve plots (rllib_depo.plotting) from real and hand-written Tune result folders."""

import glob
import json
import os

import numpy as np
import pytest
from conftest import small_depo_config

from rllib_depo.tools.errors import UserInputError
from rllib_depo.tools.plotting import (
    DIVERSITY,
    EVAL_ENSEMBLE,
    SIMILARITY,
    TRAIN_MEMBER_BEST,
    TRAIN_MEMBER_MEAN,
    TRAIN_RETURN,
    load_runs,
    plot_results,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="session")
def tune_results(ray_session, tmp_path_factory):
    """A 2-seed DEPO experiment with evaluation and a 1-seed PPO experiment, 2 iterations each."""
    from ray import tune

    from rllib_depo import ppo_config_like

    storage = tmp_path_factory.mktemp("tune")
    depo = small_depo_config(env="Pendulum-v1", k=2, batch=200).evaluation(
        evaluation_interval=1, evaluation_duration=1
    )
    depo.seed = tune.grid_search([0, 1])
    ppo = ppo_config_like(small_depo_config(env="Pendulum-v1", k=2, batch=200))
    for trainable, config, name in (("DEPO", depo, "depo_small"), ("PPO", ppo, "ppo_small")):
        results = tune.Tuner(
            trainable,
            param_space=config,
            run_config=tune.RunConfig(
                storage_path=str(storage), name=name, stop={"training_iteration": 2}, verbose=0
            ),
        ).fit()
        assert results.num_errors == 0
    return storage


def test_plot_of_real_tune_runs(tune_results, tmp_path):
    import matplotlib.image

    depo_dir, ppo_dir = tune_results / "depo_small", tune_results / "ppo_small"
    out = plot_results(
        [str(depo_dir), str(ppo_dir)], str(tmp_path / "sub" / "curves.png"), title="Pendulum"
    )
    assert out == str(tmp_path / "sub" / "curves.png")
    with open(out, "rb") as f:
        assert f.read(8) == PNG_MAGIC
    img = matplotlib.image.imread(out)
    assert img.shape[0] > 100 and img.shape[1] > 100
    assert np.ptp(img[..., :3].reshape(-1, 3), axis=0).max() > 0.5  # not one flat colour

    runs = load_runs([str(depo_dir), str(ppo_dir)])
    assert [r.algorithm for r in runs] == ["DEPO", "PPO"]
    depo, ppo = runs
    assert sorted(depo.seeds) == [0, 1] and len(depo.trials) == 2
    assert ppo.seeds == [0]
    # x values = num_env_steps_sampled_lifetime read straight from each result.json.
    files = sorted(glob.glob(str(depo_dir / "*" / "result.json")))
    assert len(files) == 2
    expected = {}
    for path in files:
        with open(path) as f:
            rows = [json.loads(line) for line in f if line.strip()]
        expected[rows[0]["config"]["seed"]] = [r["num_env_steps_sampled_lifetime"] for r in rows]
    for trial in depo.trials:
        np.testing.assert_array_equal(trial.steps, expected[trial.seed])
    common = sorted(set(expected[0]) & set(expected[1]))
    np.testing.assert_array_equal(depo.curve(EVAL_ENSEMBLE).x, common)
    for name in (EVAL_ENSEMBLE, DIVERSITY, SIMILARITY):
        assert depo.curve(name).num_seeds == 2
    assert ppo.curve(TRAIN_RETURN) is not None
    assert ppo.curve(DIVERSITY) is None and ppo.curve(EVAL_ENSEMBLE) is None


def _write_trial(exp_dir, name, params, rows):
    d = exp_dir / name
    d.mkdir(parents=True)
    (d / "params.json").write_text(json.dumps(params))
    (d / "result.json").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d


def _row(steps, ens=None, members=(), div=None):
    r = {"num_env_steps_sampled_lifetime": steps, "env_runners": {}}
    for k, v in enumerate(members):
        if v is not None:
            r["env_runners"][f"member_{k}/episode_return_mean"] = v
    if ens is not None:
        r["evaluation"] = {"ensemble": {"episode_return_mean": ens}}
        r["config"] = {"evaluation_interval": 1}
        r["training_iteration"] = steps // 100
    if div is not None:
        r["learners"] = {"default_policy": {"diversity_reward_mean": div}}
    return r


def test_seed_aggregation_by_hand(tmp_path):
    exp = tmp_path / "handmade"
    nan = float("nan")
    _write_trial(
        exp,
        "DEPO_Env_00000_0_seed=0",
        {"seed": 0, "lr": 1e-3, "num_policies": 2},
        [
            _row(100, ens=10, members=(1, 3), div=0.5),
            _row(200, members=(2, nan)),  # no evaluation this iteration; member 1 NaN
            _row(300, ens=30, members=(3, 5)),
        ],
    )
    _write_trial(
        exp,
        "DEPO_Env_00001_1_seed=1",
        {"seed": 1, "lr": 1e-3, "num_policies": 2},
        [
            _row(100, ens=20, div=1.5),
            _row(200, ens=40),
            _row(300, ens=nan),
            _row(400, ens=80),
        ],
    )
    _write_trial(
        exp,
        "DEPO_Env_00002_2_seed=2",
        {"seed": 2, "lr": 1e-3, "num_policies": 2},
        [
            _row(100, ens=0),
            _row(300, ens=90),
        ],
    )
    other_lr = {"seed": 0, "lr": 5e-4, "num_policies": 2}
    _write_trial(exp, "DEPO_Env_00003_3_seed=0", other_lr, [_row(100, ens=7)])

    runs = load_runs([str(exp)])
    assert len(runs) == 2  # lr=1e-3 (3 seeds) and lr=5e-4 (1 seed)
    run = next(r for r in runs if len(r.trials) == 3)
    assert run.algorithm == "DEPO" and sorted(run.seeds) == [0, 1, 2]
    assert "lr=0.001" in run.label and "handmade" in run.label

    # Finite points: seed 0 (100,10) (300,30); seed 1 (100,20) (200,40) (400,80);
    # seed 2 (100,0) (300,90). Common range [100, 300], grid {100, 200, 300}:
    # seed 0 -> 10 20 30, seed 1 -> 20 40 60, seed 2 -> 0 45 90.
    c = run.curve(EVAL_ENSEMBLE)
    np.testing.assert_allclose(c.x, [100, 200, 300])
    np.testing.assert_allclose(c.mean, [10, 35, 60])
    np.testing.assert_allclose(c.low, [0, 20, 30])
    np.testing.assert_allclose(c.high, [20, 45, 90])
    assert c.num_seeds == 3

    # Only seed 0 has member returns: mean (1+3)/2, 2, (3+5)/2; best 3, 2, 5.
    m = run.curve(TRAIN_MEMBER_MEAN)
    np.testing.assert_allclose(m.mean, [2, 2, 4])
    assert m.num_seeds == 1
    np.testing.assert_allclose(run.curve(TRAIN_MEMBER_BEST).mean, [3, 2, 5])
    # Diversity: seeds 0 and 1 have one point each at 100 -> mean 1.0, band 0.5..1.5.
    d = run.curve(DIVERSITY)
    np.testing.assert_allclose([d.x[0], d.mean[0], d.low[0], d.high[0]], [100, 1.0, 0.5, 1.5])
    assert run.curve(SIMILARITY) is None

    out = plot_results([str(exp / "DEPO_Env_00000_0_seed=0"), str(exp)], str(tmp_path / "h.png"))
    assert os.path.getsize(out) > 1000


def test_runs_without_diversity_draw_no_diversity_curves(tmp_path):
    # IPPO and use_diversity=False log diversity and similarity as 0 without
    # computing them: a flat 0 curve would read as a measured "no diversity".
    exp = tmp_path / "ippo"
    rows = [_row(100, ens=5, div=0.0), _row(200, ens=6, div=0.0)]
    # IPPO (its params.json, the settings given, need not say use_diversity) ...
    _write_trial(exp, "IPPO_Env_00000_0_seed=0", {"seed": 0, "num_policies": 2}, rows)
    # ... and DEPO's no-diversity ablation.
    _write_trial(
        exp, "DEPO_Env_00000_0_seed=0", {"seed": 0, "num_policies": 2, "use_diversity": False}, rows
    )
    runs = load_runs([str(exp)])
    assert sorted(r.algorithm for r in runs) == ["DEPO", "IPPO"]
    for run in runs:
        assert run.curve(DIVERSITY) is None and run.curve(SIMILARITY) is None
        assert run.curve(EVAL_ENSEMBLE) is not None
    # The same rows from a run with diversity on are a (zero) measurement.
    on = tmp_path / "depo"
    _write_trial(
        on,
        "DEPO_Env_00000_0_seed=0",
        {"seed": 0, "num_policies": 2},
        [_row(100, div=0.0), _row(200, div=0.0)],
    )
    (run,) = load_runs([str(on)])
    np.testing.assert_allclose(run.curve(DIVERSITY).mean, [0.0, 0.0])


def test_bad_inputs_name_the_path(tmp_path):
    missing = tmp_path / "no_such_dir"
    with pytest.raises(UserInputError, match="no_such_dir"):
        plot_results([str(missing)], str(tmp_path / "a.png"))
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    with pytest.raises(UserInputError, match="empty_dir.*result.json"):
        load_runs([str(empty)])
    trial = _write_trial(tmp_path / "exp", "PPO_Env_0", {"seed": 0}, [])
    with pytest.raises(UserInputError, match="PPO_Env_0.*empty"):
        load_runs([str(trial)])
    (trial / "result.json").write_text("{not json\n" + json.dumps(_row(100)) + "\n")
    with pytest.raises(UserInputError, match="PPO_Env_0.*not JSON"):
        load_runs([str(trial)])
    (trial / "result.json").write_text(json.dumps(_row(100, ens=1.0)) + "\n")
    with pytest.raises(UserInputError, match="curves.jpg"):
        plot_results([str(trial)], str(tmp_path / "curves.jpg"))
    assert not (tmp_path / "curves.jpg").exists()


def test_only_evaluation_iterations_count_as_evaluated():
    from rllib_depo.tools.plotting import evaluated

    ev = {"env_runners": {"episode_return_mean": 617.9}}
    # RLlib repeats iteration 40's evaluation in iteration 41's result.
    assert evaluated(
        {"training_iteration": 40, "config": {"evaluation_interval": 10}, "evaluation": ev}
    )
    assert not evaluated(
        {"training_iteration": 41, "config": {"evaluation_interval": 10}, "evaluation": ev}
    )
    assert not evaluated(
        {"training_iteration": 40, "config": {"evaluation_interval": None}, "evaluation": ev}
    )
    assert not evaluated({"training_iteration": 40, "config": {"evaluation_interval": 10}})


def test_ensemble_is_drawn_against_evaluated_members_when_they_were_evaluated(tmp_path):
    """Like with like: with member evaluations in the results, panel 1 compares the
    ensemble's evaluation return with the members' evaluation returns (not their
    stochastic training returns)."""
    from rllib_depo.tools.plotting import EVAL_MEMBER_BEST, EVAL_MEMBER_MEAN, _return_series

    exp = tmp_path / "evaluated"
    rows = []
    for i, (ens, ev, train) in enumerate(
        [(10, (4, 8), (100, 200)), (30, (20, 40), (300, 100))], start=1
    ):
        r = _row(i * 100, ens=ens, members=train)
        for k, v in enumerate(ev):
            r["evaluation"][f"member_{k}"] = {"episode_return_mean": v}
        rows.append(r)
    _write_trial(exp, "DEPO_Env_00000_0_seed=0", {"seed": 0, "num_policies": 2}, rows)
    (run,) = load_runs([str(exp)])
    np.testing.assert_allclose(run.curve(EVAL_MEMBER_BEST).mean, [8, 40])
    np.testing.assert_allclose(run.curve(EVAL_MEMBER_MEAN).mean, [6, 30])
    assert _return_series(run) == [EVAL_ENSEMBLE, EVAL_MEMBER_BEST, EVAL_MEMBER_MEAN]
    # Without member evaluations the training returns stand in.
    exp2 = tmp_path / "trained"
    _write_trial(
        exp2,
        "DEPO_Env_00000_0_seed=0",
        {"seed": 0, "num_policies": 2},
        [_row(100, ens=1, members=(2, 3))],
    )
    (run2,) = load_runs([str(exp2)])
    assert _return_series(run2) == [EVAL_ENSEMBLE, TRAIN_MEMBER_BEST, TRAIN_MEMBER_MEAN]
