"""Which policies an evaluation scores (``evaluation_policies``) and what it costs."""

import pytest
from conftest import small_depo_config

from rllib_depo import DEPOConfig
from rllib_depo.names import EPISODE_RETURN_MEAN

ENV = "Hopper-v5"
K = 3


def test_default_scores_members_and_ensemble_and_the_deployed_aggregation_last():
    assert DEPOConfig().evaluated_policies() == (True, ["ensemble"])
    assert DEPOConfig().training(aggregation="median").evaluated_policies() == (
        True,
        ["ensemble", "median"],
    )
    everything = DEPOConfig().evaluation(
        evaluation_policies=["voting", "members", "elite", "median", "ensemble"]
    )
    assert everything.evaluated_policies() == (True, ["median", "elite", "voting", "ensemble"])
    assert DEPOConfig().evaluation(evaluation_policies="ensemble").evaluated_policies() == (
        False,
        ["ensemble"],
    )


@pytest.mark.parametrize(
    "policies, aggregation, match",
    [
        (["ensemble", "elite"], "average", "but not 'members'"),
        (["ensemble"], "median", "but not 'members'"),
        (["members", "mixture"], "average", "'mixture'.* not known"),
    ],
)
def test_evaluation_policies_are_checked(policies, aggregation, match):
    config = (
        DEPOConfig()
        .environment(ENV)
        .training(aggregation=aggregation)
        .evaluation(evaluation_policies=policies)
    )
    with pytest.raises(ValueError, match=match):
        config.validate()


@pytest.mark.parametrize(
    "policies, scored",
    [
        (["ensemble"], {"ensemble"}),
        (None, {"ensemble"} | {f"member_{k}" for k in range(K)}),
        (
            ["members", "ensemble", "voting"],
            {"ensemble", "voting"} | {f"member_{k}" for k in range(K)},
        ),
    ],
)
def test_evaluation_scores_exactly_the_chosen_policies(ray_session, policies, scored):
    config = small_depo_config(env=ENV, k=K, batch=300).evaluation(
        evaluation_interval=1, evaluation_duration=1
    )
    if policies is not None:
        config.evaluation(evaluation_policies=policies)
    algo = config.build_algo()
    try:
        ev = algo.train()["evaluation"]
    finally:
        algo.stop()
    policies_in_result = {k for k, v in ev.items() if isinstance(v, dict) and k != "env_runners"}
    assert policies_in_result == scored
    for name in scored:
        assert ev[name]["num_episodes"] == 1, name  # evaluation_duration episodes each
        assert ev[name][EPISODE_RETURN_MEAN] > 0, name


# Checkpoints the learning study committed, written by earlier versions of this package
# (2026-12-16 and 2026-12-17): a checkpoint pickles names of DEPO's methods, so renaming
# or removing one breaks loading them.
STUDY_CHECKPOINTS = [
    "benchmarks/study/confirmation/final/hopper-depo-seed0.tar.gz",
    "benchmarks/study/confirmation/final/hopper-depo-default-kltarget10-seed0.tar.gz",
]


@pytest.mark.parametrize("archive", STUDY_CHECKPOINTS)
def test_checkpoints_of_earlier_versions_still_load_and_act(tmp_path, archive):
    import glob
    import math
    import os
    import tarfile

    from rllib_depo.tools.evaluation import CheckpointPolicy

    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), archive)
    with tarfile.open(root) as tar:
        tar.extractall(tmp_path, filter="data")
    (ckpt,) = glob.glob(str(tmp_path / "*" / "*" / "checkpoint_*"))
    policy = CheckpointPolicy(ckpt, seed=10_000)
    try:
        assert policy.is_depo
        run = policy.run(1, aggregation="average")
        # A trained Hopper policy: finite and well above a random one (about 20).
        assert math.isfinite(run.mean) and run.mean > 200
    finally:
        policy.close()
