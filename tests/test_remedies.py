"""The small-budget remedies (kl_reference, bounded_diversity, grad_clip_scope,
observation_filter) and deterministic evaluation, each against an independent
reference: numpy forwards of the members' weight slices, numpy KLs, norms and
clips recomputed from unclipped gradients.
"""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    connector_batch,
    module_of,
    numpy_kl_rule,
    numpy_member_forward,
    small_depo_config,
)
from ray.rllib.core import COMPONENT_ENV_TO_MODULE_CONNECTOR, DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

from rllib_depo import DEPOConfig, IPPOConfig, ppo_config_like
from rllib_depo.depo_learner import kl_target_now
from rllib_depo.names import (
    ACTION_STD,
    ACTOR_GRAD_NORM,
    CRITIC_GRAD_NORM,
    DIV_REWARDS,
    DVN_GRAD_NORM,
    KL,
    KL_SIGNAL,
    KL_TARGET,
    MEANS_OUT_OF_BOUNDS,
    MEMBER_SPREAD,
    MEMBER_SPREAD_COLUMN,
    OLD_LOG_STD,
    OLD_MEANS,
    OUT_OF_BOUNDS_COLUMN,
    STEP_KL,
)
from rllib_depo.torch.depo_torch_rl_module import action_bounds

ENV = "Hopper-v5"
K = 3


def build(batch=300, **training):
    cfg = small_depo_config(env=ENV, k=K, batch=batch, **training)
    learner = cfg.build_learner(env=gym.make(ENV))
    runner = SingleAgentEnvRunner(config=cfg)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    return cfg, learner, runner, runner.sample(num_timesteps=batch)


def all_means(module, obs):
    """(K, B, A) numpy action means of every member."""
    return np.stack([numpy_member_forward(module.actor, k, obs) for k in range(K)])


def numpy_kl(mu_p, ls_p, mu_q, ls_q):
    """KL(p || q) of diagonal Gaussians, summed over the last axis."""
    vp, vq = np.exp(2 * ls_p), np.exp(2 * ls_q)
    return (ls_q - ls_p + (vp + (mu_p - mu_q) ** 2) / (2 * vq) - 0.5).sum(-1)


def loss_stats(learner, batch):
    """Per-member statistics (metric name -> (K,)) of one loss call."""
    module = module_of(learner)
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)
    learner._depo_iteration.clear()
    fwd = module.forward_train(batch)
    learner.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID, config=config, batch=batch, fwd_out=fwd
    )
    learner._depo_minibatch.clear()
    return {name: v.numpy() for name, v in learner._depo_iteration[DEFAULT_MODULE_ID].sums.items()}


def perturb_actor(module, scale=0.05, seed=1):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in list(module.actor.parameters()) + [module.log_std]:
            p.add_(scale * torch.randn(p.shape, generator=gen))


# ---- deterministic evaluation ----------------------------------------------------


@pytest.mark.parametrize("config_cls", [DEPOConfig, IPPOConfig])
def test_evaluation_is_deterministic_unless_asked_otherwise(config_cls):
    config = config_cls().environment(ENV).evaluation(evaluation_interval=1)
    assert config.get_evaluation_config_object().explore is False
    assert ppo_config_like(config).get_evaluation_config_object().explore is False
    exploring = (
        config_cls()
        .environment(ENV)
        .evaluation(evaluation_interval=1, evaluation_config={"explore": True})
    )
    assert exploring.get_evaluation_config_object().explore is True
    assert ppo_config_like(exploring).get_evaluation_config_object().explore is True
    # Training still explores: members sample their own actions.
    assert config.explore is True


# ---- kl_reference ----------------------------------------------------------------


def test_kl_to_behaviour_and_to_own_old_policy_match_numpy():
    _, behaviour_learner, _, episodes = build(kl_reference="behaviour")
    _, own_learner, _, _ = build(kl_reference="own")
    own_learner.module.set_state(behaviour_learner.module.get_state())
    own_batch = connector_batch(own_learner, episodes)
    behaviour_batch = connector_batch(behaviour_learner, episodes)
    assert OLD_MEANS not in behaviour_batch
    module = module_of(own_learner)
    obs = own_batch[Columns.OBS].double().numpy()
    old_mu = all_means(module, obs)  # (K, B, A), before the update
    old_ls = module.log_std.detach().double().numpy()
    np.testing.assert_allclose(
        own_batch[OLD_MEANS].numpy().transpose(1, 0, 2), old_mu, rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(own_batch[OLD_LOG_STD].numpy()[0], old_ls, rtol=0, atol=0)

    # Before any step the own-policy KL is 0; after a step both KLs follow numpy.
    kl_row = KL
    assert np.abs(loss_stats(own_learner, own_batch)[kl_row]).max() < 1e-6
    for learner in (own_learner, behaviour_learner):
        perturb_actor(module_of(learner))
    new_mu = all_means(module, obs)
    new_ls = module.log_std.detach().double().numpy()
    valid = own_batch[Columns.LOSS_MASK].numpy().astype(bool)
    own_ref = numpy_kl(old_mu, old_ls[:, None], new_mu, new_ls[:, None])[:, valid].mean(1)
    dist = behaviour_batch[Columns.ACTION_DIST_INPUTS].double().numpy()
    b_mu, b_ls = dist[:, :3], dist[:, 3:]
    behaviour_ref = numpy_kl(b_mu[None], b_ls[None], new_mu, new_ls[:, None])[:, valid].mean(1)
    np.testing.assert_allclose(loss_stats(own_learner, own_batch)[kl_row], own_ref, rtol=1e-4)
    np.testing.assert_allclose(
        loss_stats(behaviour_learner, behaviour_batch)[kl_row], behaviour_ref, rtol=1e-4
    )
    # On other members' rows the two measure different things.
    assert np.abs(own_ref - behaviour_ref).min() > 1e-3


@pytest.mark.parametrize("reference", ["own", "behaviour"])
def test_kl_gradient_pulls_each_member_toward_its_reference(reference):
    """With zero advantages and no diversity only the KL term moves the means:
    dLoss/dmu_k(s) = c_k (mu_k(s) - mu_ref(s)) / sigma_k^2 / n (numpy), the reference
    being member k's old mean ("own") or the row's behaviour mean ("behaviour")."""
    _, learner, _, episodes = build(kl_reference=reference, use_diversity=False, kl_coeff=0.7)
    batch = connector_batch(learner, episodes)
    batch["advantages"] = torch.zeros_like(batch["advantages"])
    module = module_of(learner)
    perturb_actor(module, scale=0.2)
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)
    fwd = module.forward_train(batch)
    loss = learner.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID, config=config, batch=batch, fwd_out=fwd
    )
    (g,) = torch.autograd.grad(loss, fwd["depo_means"])  # (K, B, A)
    mu = fwd["depo_means"].detach().double().numpy()
    if reference == "own":
        ref = batch[OLD_MEANS].double().numpy().transpose(1, 0, 2)
    else:
        ref = batch[Columns.ACTION_DIST_INPUTS].double().numpy()[None, :, :3]
    valid = batch[Columns.LOSS_MASK].double().numpy()
    var = np.exp(2 * module.log_std.detach().double().numpy())[:, None, :]
    expected = 0.7 * (mu - ref) / var * valid[None, :, None] / valid.sum()
    np.testing.assert_allclose(g.double().numpy(), expected, rtol=1e-4, atol=1e-9)


# ---- kl_adaptation ---------------------------------------------------------------


def test_own_step_adaptation_keeps_the_behaviour_penalty_and_measures_the_own_step():
    """kl_adaptation="own_step" with kl_reference="behaviour": the batch carries
    pi_k_old, the penalty's KL is still KL(pi_i || pi_k) and the logged step KL is
    KL(pi_k_old || pi_k), both against numpy."""
    _, learner, _, episodes = build(kl_reference="behaviour", kl_adaptation="own_step")
    batch = connector_batch(learner, episodes)
    module = module_of(learner)
    obs = batch[Columns.OBS].double().numpy()
    old_mu, old_ls = all_means(module, obs), module.log_std.detach().double().numpy()
    np.testing.assert_allclose(
        batch[OLD_MEANS].numpy().transpose(1, 0, 2), old_mu, rtol=1e-5, atol=1e-5
    )
    assert np.abs(loss_stats(learner, batch)[STEP_KL]).max() < 1e-6  # no step yet
    perturb_actor(module)
    new_mu, new_ls = all_means(module, obs), module.log_std.detach().double().numpy()
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    step_ref = numpy_kl(old_mu, old_ls[:, None], new_mu, new_ls[:, None])[:, valid].mean(1)
    dist = batch[Columns.ACTION_DIST_INPUTS].double().numpy()
    behaviour_ref = numpy_kl(dist[None, :, :3], dist[None, :, 3:], new_mu, new_ls[:, None])
    stats = loss_stats(learner, batch)
    np.testing.assert_allclose(stats[KL], behaviour_ref[:, valid].mean(1), rtol=1e-4)
    np.testing.assert_allclose(stats[STEP_KL], step_ref, rtol=1e-4)


@pytest.mark.parametrize("adaptation", ["penalty", "own_step"])
def test_kl_coefficient_follows_ppos_rule_on_the_chosen_kl(adaptation):
    """After one update each member's coefficient is kl_coeff x (1.5 if its KL > 2
    kl_target, 0.5 if < kl_target / 2, else 1), PPO's rule worked by hand on the
    logged KL that ``kl_adaptation`` names. Freshly initialised members are far apart
    and one small epoch barely moves them, so the penalty's KL (to the behaviour
    member) is above 2 kl_target and the own step below kl_target / 2: reading the
    wrong KL gives the other factor."""
    target, c0 = 0.02, 0.5
    _, learner, _, episodes = build(
        kl_reference="behaviour", kl_adaptation=adaptation, kl_target=target, kl_coeff=c0
    )
    logged = learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=300)[
        DEFAULT_MODULE_ID
    ]

    def per_member(name):
        return np.array([float(logged[f"member_{k}/{name}"].peek()) for k in range(K)])

    penalty_kl = per_member(KL)
    assert (penalty_kl > 2 * target).all()
    if adaptation == "own_step":
        signal = per_member(STEP_KL)
        assert (signal < target / 2).all()
    else:
        signal = penalty_kl
        assert f"member_0/{STEP_KL}" not in logged  # pi_k_old is not computed
    expected = numpy_kl_rule(c0, signal, target)
    coeffs = learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].detach().numpy()
    np.testing.assert_allclose(coeffs, expected, rtol=1e-6)
    np.testing.assert_allclose(per_member("kl_coeff"), expected, rtol=1e-6)


# ---- kl_window -------------------------------------------------------------------


def test_kl_window_last_reads_the_last_minibatchs_kl_as_rllibs_ppo():
    """kl_window="last": PPO's rule reads the KL of the iteration's last minibatch
    (RLlib's PPO: ``peek`` of a window-1 stat), "mean" the mean over its minibatches.
    Three epochs of one full-batch minibatch: the rule's own-step KLs are 0 (no step
    yet), L2 and L3. References: numpy's KL(pi_k_old || pi_k) on the batch, with pi_k
    after one (L2) and two (L3) updates of twin learners. kl_target = max_k L3 / 2.5 puts that
    member's L3 above twice the target and its mean (0 + L2 + L3) / 3 below, so
    reading either for the other gives another factor."""
    c0 = 0.5
    _, base, _, episodes = build(kl_adaptation="own_step", kl_coeff=c0)
    start = base.get_state()
    batch = connector_batch(base, episodes)
    obs = batch[Columns.OBS].double().numpy()
    valid = batch[Columns.LOSS_MASK].numpy().astype(bool)
    rows = len(obs)  # one minibatch of every row (with the episodes' bootstrap rows)
    module = module_of(base)
    old_mu, old_ls = all_means(module, obs), module.log_std.detach().double().numpy()

    def step_kl_after(epochs):
        """numpy's KL(pi_k_old || pi_k) on the batch after ``epochs`` twin updates."""
        twin = small_depo_config(env=ENV, k=K, kl_adaptation="own_step", kl_coeff=c0).build_learner(
            env=gym.make(ENV)
        )
        twin.set_state(start)
        twin.update(episodes=copy.deepcopy(episodes), num_epochs=epochs, minibatch_size=rows)
        m = module_of(twin)
        new_mu, new_ls = all_means(m, obs), m.log_std.detach().double().numpy()
        return numpy_kl(old_mu, old_ls[:, None], new_mu, new_ls[:, None])[:, valid].mean(1)

    second, last = step_kl_after(1), step_kl_after(2)
    mean = (0.0 + second + last) / 3  # minibatch 1's own step is 0
    target = float(last.max()) / 2.5

    def run(window):
        cfg = small_depo_config(
            env=ENV, k=K, kl_adaptation="own_step", kl_coeff=c0, kl_target=target, kl_window=window
        )
        learner = cfg.build_learner(env=gym.make(ENV))
        learner.set_state(start)
        logged = learner.update(
            episodes=copy.deepcopy(episodes), num_epochs=3, minibatch_size=rows
        )[DEFAULT_MODULE_ID]
        signal, step_kl = (
            np.array([float(logged[f"member_{k}/{name}"].peek()) for k in range(K)])
            for name in (KL_SIGNAL, STEP_KL)
        )
        return signal, step_kl, learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].numpy()

    assert (
        numpy_kl_rule(c0, last, target) != numpy_kl_rule(c0, mean, target)
    ).any()  # the two windows give other factors
    for window, expected in (("last", last), ("mean", mean)):
        signal, step_kl, coeffs = run(window)
        # float32 KLs of order 1e-5: atol 1e-7 is 0.5% of the smallest
        np.testing.assert_allclose(signal, expected, rtol=1e-3, atol=1e-7)
        np.testing.assert_allclose(step_kl, mean, rtol=1e-3, atol=1e-7)  # logged: the mean
        np.testing.assert_allclose(coeffs, numpy_kl_rule(c0, expected, target), rtol=1e-6)


def test_kl_window_defaults_to_the_mean_and_survives_the_config_round_trips():
    assert DEPOConfig().kl_window == "mean"
    assert DEPOConfig.paper().kl_window == "mean"
    assert IPPOConfig().kl_window == "mean"
    assert DEPOConfig.from_dict({"kl_window": "last"}).kl_window == "last"
    state = DEPOConfig().environment(ENV).training(kl_window="last").get_state()
    assert DEPOConfig.from_state(dict(state)).kl_window == "last"
    old = {k: v for k, v in state.items() if k != "kl_window"}
    assert DEPOConfig.from_state(old).kl_window == "mean"  # saved before the setting


# ---- kl_target_schedule ------------------------------------------------------------


@pytest.mark.parametrize(
    "steps, expected",
    # RLlib's piecewise-linear schedule worked by hand: 0.1 + (t / 500k) (0.01 - 0.1),
    # the last value held after 500k.
    [(0, 0.1), (100_000, 0.082), (250_000, 0.055), (500_000, 0.01), (2_000_000, 0.01)],
)
def test_kl_target_now_interpolates_the_schedule(steps, expected):
    config = DEPOConfig().training(kl_target_schedule=[[0, 0.1], [500_000, 0.01]])
    timesteps = {NUM_ENV_STEPS_SAMPLED_LIFETIME: steps}
    assert kl_target_now(config, timesteps) == pytest.approx(expected, rel=1e-9)
    assert kl_target_now(DEPOConfig().training(kl_target=0.03), timesteps) == 0.03


@pytest.mark.parametrize("steps, factor", [(0, 0.5), (300, 1.5)])
def test_kl_coefficient_adapts_against_the_scheduled_target(steps, factor):
    """PPO's rule reads the target at the iteration's lifetime env steps: at 0 steps
    the schedule's 0.02, where one small epoch's own step is below 0.02 / 2 (x0.5);
    at 300 steps 1e-7, where the same step is above 2e-7 (x1.5). The constant
    kl_target (0.02 too) would halve the coefficient at both."""
    c0 = 0.5
    _, learner, _, episodes = build(
        kl_reference="behaviour",
        kl_adaptation="own_step",
        kl_target=0.02,
        kl_coeff=c0,
        kl_target_schedule=[[0, 0.02], [300, 1e-7]],
    )
    logged = learner.update(
        episodes=copy.deepcopy(episodes),
        timesteps={NUM_ENV_STEPS_SAMPLED_LIFETIME: steps},
        num_epochs=1,
        minibatch_size=300,
    )[DEFAULT_MODULE_ID]
    step_kl = np.array([float(logged[f"member_{k}/{STEP_KL}"].peek()) for k in range(K)])
    target = 0.02 if steps == 0 else 1e-7
    assert float(logged[KL_TARGET].peek()) == pytest.approx(target, rel=1e-6)
    assert (step_kl < 0.01).all() and (step_kl > 2e-7).all()
    coeffs = learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].detach().numpy()
    np.testing.assert_allclose(coeffs, np.full(K, c0 * factor), rtol=1e-6)


def test_kl_target_is_not_logged_without_a_schedule():
    _, learner, _, episodes = build(kl_adaptation="own_step")
    logged = learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=300)[
        DEFAULT_MODULE_ID
    ]
    assert KL_TARGET not in logged


@pytest.mark.parametrize(
    "setting, match",
    [
        ({"kl_target": [[0, 0.1], [10, 0.01]]}, r"must be a number > 0.*kl_target_schedule="),
        ({"kl_target": 0.0}, "kl_target=0.0 must be a number > 0"),
        ({"kl_target_schedule": 0.1}, "kl_target_schedule=0.1 is not a schedule"),
        ({"kl_target_schedule": [[0, 0.1]]}, "Must be a list of 2 or more"),
        ({"kl_target_schedule": [[10, 0.1], [20, 0.01]]}, "the first timestep must be 0"),
        ({"kl_target_schedule": [[0, 0.1], [20, -0.01]]}, r"\[20, -0.01\] is not \[env steps"),
        ({"kl_target_schedule": [[0, 0.1], [20, 0.05], [10, 0.01]]}, "env steps .* decrease"),
        (
            {"kl_target_schedule": [[0, 0.1], [20, 0.01]], "use_kl_loss": False},
            "has no effect with use_kl_loss=False",
        ),
    ],
)
def test_bad_kl_targets_are_refused_with_the_fix(setting, match):
    with pytest.raises(ValueError, match=match):
        DEPOConfig().environment(ENV).training(**setting).validate()


def test_a_kl_target_schedule_survives_the_config_round_trips():
    """Tune and checkpoints carry the config as a dict or as its state; PPO gets the
    constant kl_target (its rule has no schedule)."""
    schedule = [[0, 0.1], [500_000, 0.01]]
    config = DEPOConfig().environment(ENV).training(kl_target_schedule=schedule)
    assert DEPOConfig.from_dict(config.to_dict()).kl_target_schedule == schedule
    assert DEPOConfig.from_state(config.get_state()).kl_target_schedule == schedule
    old = {k: v for k, v in config.get_state().items() if k != "kl_target_schedule"}
    assert DEPOConfig.from_state(old).kl_target_schedule is None
    assert ppo_config_like(config).kl_target == config.kl_target == 0.01


def test_the_default_schedule_gives_way_to_a_constant_kl_target():
    """DEPOConfig() schedules kl_target (round 9); asking for a constant kl_target,
    by method or by dict (Tune, YAML), gets that constant; the paper's preset, IPPO
    and PPO keep RLlib's constant target; no two configs share the schedule's list."""
    default = [[0, 0.1], [500_000, 0.01]]
    assert DEPOConfig().kl_target_schedule == default
    assert DEPOConfig().training(kl_target=0.02).kl_target_schedule is None
    assert DEPOConfig.from_dict({"kl_target": 0.02}).kl_target_schedule is None
    both = DEPOConfig().training(kl_target=0.02, kl_target_schedule=[[0, 0.2], [10, 0.02]])
    assert both.kl_target_schedule == [[0, 0.2], [10, 0.02]]
    assert DEPOConfig.from_dict(DEPOConfig().to_dict()).kl_target_schedule == default
    assert DEPOConfig.paper().kl_target_schedule is None
    assert IPPOConfig().kl_target_schedule is None
    first = DEPOConfig()
    first.kl_target_schedule[1][1] = 0.5
    assert DEPOConfig().kl_target_schedule == default


@pytest.mark.parametrize("config_cls", [DEPOConfig, IPPOConfig])
def test_a_config_saved_before_kl_adaptation_comes_back_with_the_rule_it_trained_with(
    config_cls,
):
    """Checkpoints hold the config's state (AlgorithmConfig.get_state); one written
    before the setting existed has no kl_adaptation and was trained with "penalty"."""
    state = config_cls().environment(ENV).training(kl_adaptation="own_step").get_state()
    assert config_cls.from_state(dict(state)).kl_adaptation == "own_step"
    old = {k: v for k, v in state.items() if k != "kl_adaptation"}
    restored = config_cls.from_state(old)
    assert type(restored) is config_cls and restored.kl_adaptation == "penalty"
    assert DEPOConfig().kl_adaptation == "own_step"  # a new config gets the default


# ---- bounded_diversity ----------------------------------------------------------


def test_action_bounds_follow_rllibs_action_normalisation():
    box = gym.spaces.Box(low=np.array([-2.0, 0.0]), high=np.array([2.0, 5.0]))
    np.testing.assert_array_equal(action_bounds(box, True)[0], [-1.0, -1.0])
    np.testing.assert_array_equal(action_bounds(box, True)[1], [1.0, 1.0])
    np.testing.assert_array_equal(action_bounds(box, False)[0], [-2.0, 0.0])
    np.testing.assert_array_equal(action_bounds(box, False)[1], [2.0, 5.0])
    unbounded = gym.spaces.Box(low=-np.inf, high=np.inf, shape=(2,))
    assert np.all(np.isinf(action_bounds(unbounded, True)[1]))


def _scale_actor_output(module, factor):
    with torch.no_grad():
        last = [m for m in module.actor.net if hasattr(m, "weight")][-1]
        last.weight.mul_(factor)
        last.bias.mul_(factor)


@pytest.mark.parametrize("bounded", [True, False])
def test_diversity_reward_and_eq6_average_use_executed_actions_when_bounded(bounded):
    _, learner, _, episodes = build(bounded_diversity=bounded, tau=0.5)
    module = module_of(learner)
    _scale_actor_output(module, 40.0)  # means far outside [-1, 1]
    batch = connector_batch(learner, episodes)
    obs = batch[Columns.OBS].double().numpy()
    mu = all_means(module, obs)
    mu_t = np.stack([numpy_member_forward(module.target_actor, k, obs) for k in range(K)])
    assert (np.abs(mu) > 1).mean() > 0.2
    clip = (lambda x: np.clip(x, -1, 1)) if bounded else (lambda x: x)
    ref = (np.square(clip(mu)[:, None] - clip(mu_t)[None]).sum(-1)).mean(1)  # (K, B)
    np.testing.assert_allclose(batch[DIV_REWARDS].double().numpy().T, ref, rtol=1e-4, atol=1e-5)
    # The diagnostics: spread among current members, fraction out of bounds.
    spread = np.square(mu[:, None] - mu[None]).sum(-1).mean(1)
    np.testing.assert_allclose(
        batch[MEMBER_SPREAD_COLUMN].double().numpy().T, spread, rtol=1e-4, atol=1e-5
    )
    np.testing.assert_allclose(
        batch[OUT_OF_BOUNDS_COLUMN].double().numpy().T, (np.abs(mu) > 1).mean(-1), atol=1e-6
    )
    # Eq. 6, deterministic: the average of the (executed) member means.
    module.set_policy_mode("ensemble")
    out = module.forward_inference({Columns.OBS: batch[Columns.OBS][:50]})
    mean = out[Columns.ACTION_DIST_INPUTS][:, :3].double().numpy()
    np.testing.assert_allclose(mean, clip(mu[:, :50]).mean(0), rtol=1e-5, atol=1e-5)


def test_exploring_bounded_ensemble_averages_clipped_member_samples():
    _, learner, _, episodes = build(bounded_diversity=True)
    module = module_of(learner)
    _scale_actor_output(module, 40.0)
    obs = connector_batch(learner, episodes)[Columns.OBS][:50]
    module.set_policy_mode("ensemble")
    with torch.no_grad():
        module.log_std.fill_(-20.0)  # samples == means: the deterministic value
    out = module.forward_exploration({Columns.OBS: obs})
    ref = np.clip(all_means(module, obs.double().numpy()), -1, 1).mean(0)
    np.testing.assert_allclose(out[Columns.ACTIONS].double().numpy(), ref, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        module.log_std.fill_(1.0)
    acts = module.forward_exploration({Columns.OBS: obs})[Columns.ACTIONS]
    assert acts.abs().max() <= 1.0 and not torch.allclose(
        acts, torch.as_tensor(ref, dtype=acts.dtype)
    )


# ---- grad_clip_scope -----------------------------------------------------------


def _gradients(scope, grad_clip, episodes=None, logged=None):
    """Each network's (K, n) gradient after `postprocess_gradients`; ``logged`` (a dict)
    receives the pre-clip norms the learner logs for the iteration."""
    cfg, learner, _, sampled = build(grad_clip=grad_clip, grad_clip_scope=scope)
    episodes = episodes or sampled
    batch = connector_batch(learner, episodes)
    module = module_of(learner)
    config = learner.config.get_config_for_module(DEFAULT_MODULE_ID)
    fwd = module.forward_train(batch)
    loss = learner.compute_loss_for_module(
        module_id=DEFAULT_MODULE_ID, config=config, batch=batch, fwd_out=fwd
    )
    grads = learner.postprocess_gradients(learner.compute_gradients({DEFAULT_MODULE_ID: loss}))
    if logged is not None:
        logged.update(
            {
                k: v.double().numpy()
                for k, v in learner._depo_iteration[DEFAULT_MODULE_ID].sums.items()
            }
        )
    nets = {
        "actor": list(module.actor.parameters()) + [module.log_std],
        "critic": list(module.critic.parameters()),
        "dvn": list(module.dvn.parameters()),
    }
    flat = {
        n: torch.cat([grads[learner.get_param_ref(p)].reshape(K, -1) for p in ps], 1)
        .double()
        .numpy()
        for n, ps in nets.items()
    }
    return flat, episodes


@pytest.mark.parametrize("scope", ["member", "network"])
def test_gradient_clipping_scope_against_norms_of_the_unclipped_gradients(scope):
    raw, episodes = _gradients(scope, None)
    norms = {n: np.linalg.norm(g, axis=1) for n, g in raw.items()}
    clip = 0.5 * min(v.min() for v in norms.values())  # every piece of every member is clipped
    clipped, _ = _gradients(scope, clip, episodes)
    member_norm = np.sqrt(sum(v**2 for v in norms.values()))
    for name, g in raw.items():
        factor = clip / (member_norm if scope == "member" else norms[name])
        np.testing.assert_allclose(clipped[name], g * factor[:, None], rtol=1e-4, atol=1e-9)
    if scope == "network":
        for name in raw:
            np.testing.assert_allclose(np.linalg.norm(clipped[name], axis=1), clip, rtol=1e-4)


@pytest.mark.parametrize(
    "scope, grad_clip", [("member", 1e-3), ("network", 1e-3), ("network", None)]
)
def test_logged_gradient_norms_are_each_networks_before_clipping(scope, grad_clip):
    raw, episodes = _gradients("network", None)  # unclipped: the reference
    logged = {}
    _gradients(scope, grad_clip, episodes, logged=logged)
    for name, key in (
        ("actor", ACTOR_GRAD_NORM),
        ("critic", CRITIC_GRAD_NORM),
        ("dvn", DVN_GRAD_NORM),
    ):
        np.testing.assert_allclose(logged[key], np.linalg.norm(raw[name], axis=1), rtol=1e-5)


def test_default_clip_scope_is_per_network_and_ippo_and_paper_clip_per_member():
    """DEPOConfig() clips each network on its own (round 13); the paper's preset and IPPO,
    K PPO policies, keep the one clip over actor and critic that RLlib's PPO applies to
    its module; a dict (Tune, YAML) still chooses either, and survives a round trip."""
    assert DEPOConfig().grad_clip_scope == "network"
    assert DEPOConfig.paper().grad_clip_scope == "member"
    assert IPPOConfig().grad_clip_scope == "member"
    assert DEPOConfig.from_dict({"grad_clip_scope": "member"}).grad_clip_scope == "member"
    assert DEPOConfig.from_dict(DEPOConfig().to_dict()).grad_clip_scope == "network"
    assert IPPOConfig.from_dict(IPPOConfig().to_dict()).grad_clip_scope == "member"


# ---- observation_filter ----------------------------------------------------------


def _filter_pieces(config):
    from ray.rllib.connectors.env_to_module import MeanStdFilter

    env = gym.vector.SyncVectorEnv([lambda: gym.make(ENV)])
    pipe = config.build_env_to_module_connector(env=env)
    return [
        (type(c).__name__, c._update_stats) for c in pipe.connectors if isinstance(c, MeanStdFilter)
    ]


def test_mean_std_filter_updates_in_training_and_is_frozen_in_evaluation():
    depo = DEPOConfig().environment(ENV).env_runners(observation_filter="MeanStdFilter")
    assert _filter_pieces(depo) == [("MeanStdFilter", True)]
    assert _filter_pieces(depo.get_evaluation_config_object()) == [("MeanStdFilter", False)]
    ppo = ppo_config_like(depo)
    assert _filter_pieces(ppo) == [("MeanStdFilter", True)]
    assert _filter_pieces(ppo.get_evaluation_config_object()) == [("MeanStdFilter", False)]
    # On by default; "NoFilter" turns it off (for PPO too).
    assert _filter_pieces(DEPOConfig().environment(ENV)) == [("MeanStdFilter", True)]
    off = DEPOConfig().environment(ENV).env_runners(observation_filter="NoFilter")
    assert _filter_pieces(off) == [] and _filter_pieces(ppo_config_like(off)) == []


def test_a_settings_dict_gets_the_filter_once_after_the_users_pieces():
    """The YAML path (a settings dict, `mean_std_filter_settings`) builds the same
    pipelines as `install_mean_std_filter`: the user's piece first, then the filter,
    updating in training and frozen in evaluation; the user's evaluation overrides kept."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.connectors.env_to_module import FlattenObservations

    from rllib_depo.observation_filter import mean_std_filter_settings

    def user_pieces(env=None, spaces=None, device=None):
        return [FlattenObservations()]

    settings = {"env_to_module_connector": user_pieces, "evaluation_config": {"explore": False}}
    once = mean_std_filter_settings(settings)
    assert mean_std_filter_settings(once) == once  # installing twice adds nothing
    assert "env_to_module_connector" in settings  # the user's dict is not changed
    ppo = PPOConfig().environment(ENV).update_from_dict(once)
    evaluation = ppo.get_evaluation_config_object()
    assert evaluation.explore is False
    env = gym.vector.SyncVectorEnv([lambda: gym.make(ENV)])
    for config, updating in ((ppo, True), (evaluation, False)):
        names = [type(c).__name__ for c in config.build_env_to_module_connector(env=env).connectors]
        assert names.count("FlattenObservations") == 1 and names.count("MeanStdFilter") == 1, names
        assert names.index("FlattenObservations") < names.index("MeanStdFilter"), names
        assert _filter_pieces(config) == [("MeanStdFilter", updating)]


def _filter_count(env_runner):
    (piece,) = [
        c for c in env_runner._env_to_module.connectors if type(c).__name__ == "MeanStdFilter"
    ]
    return int(piece.get_state()[None]["running_stats"][0]["num_pushes"])


def test_local_evaluation_runner_gets_the_training_filter_statistics(ray_session, tmp_path):
    """RLlib 2.61 syncs connector states to remote evaluation runners only; DEPO's
    evaluation copies them to a local one, and evaluating does not change them."""
    from rllib_depo.tools.evaluation import CheckpointPolicy

    config = (
        small_depo_config(env=ENV, k=K, batch=300)
        .env_runners(observation_filter="MeanStdFilter")
        .evaluation(evaluation_interval=1, evaluation_duration=1, evaluation_num_env_runners=0)
    )
    algo = config.build_algo()
    try:
        algo.train()
        trained = _filter_count(algo.env_runner)
        assert trained >= 300
        assert _filter_count(algo.eval_env_runner) == trained
        path = algo.save_to_path(str(tmp_path / "ckpt"))
    finally:
        algo.stop()
    policy = CheckpointPolicy(path)
    try:
        assert _filter_count(policy.runner) == trained
        policy.run(1, member=0)
        assert _filter_count(policy.runner) == trained  # evaluating does not update it
    finally:
        policy.close()


# DEPO with a local evaluation runner: test_local_evaluation_runner_gets_the_training_filter_statistics.
@pytest.mark.parametrize("algo_name, eval_runners", [("DEPO", 1), ("PPO", 1), ("PPO", 0)])
def test_evaluation_runners_get_the_training_filter_statistics(
    ray_session, algo_name, eval_runners
):
    """RLlib 2.61 sends remote evaluation runners the weights and then the connector
    states as two asynchronous requests and drops the second (one request in flight per
    runner), and skips a local evaluation runner, so either would evaluate with an empty
    filter: DEPO's evaluation and, for RLlib's PPO, the ``on_evaluate_start`` callback
    of `install_mean_std_filter` set them. Reference: the training runner's own
    statistics, after evaluating."""
    config = (
        small_depo_config(env=ENV, k=K, batch=300)
        .env_runners(observation_filter="MeanStdFilter")
        .evaluation(
            evaluation_interval=1,
            evaluation_duration=1,
            evaluation_num_env_runners=eval_runners,
        )
    )
    algo = (ppo_config_like(config) if algo_name == "PPO" else config).build_algo()
    try:
        for _ in range(2):
            algo.train()
            trained = _filter_count(algo.env_runner)
            assert trained >= 300
            if not eval_runners:
                assert _filter_count(algo.eval_env_runner) == trained
                continue
            states = algo.eval_env_runner_group.foreach_env_runner(
                "get_state",
                kwargs={"components": [COMPONENT_ENV_TO_MODULE_CONNECTOR]},
                local_env_runner=False,
            )
            filters = [s[COMPONENT_ENV_TO_MODULE_CONNECTOR]["MeanStdFilter"] for s in states]
            assert [f[None]["running_stats"][0]["num_pushes"] for f in filters] == [trained]
    finally:
        algo.stop()


# ---- kl_coeff_min ----------------------------------------------------------------


@pytest.mark.parametrize(
    "target, floor, updates, expected",
    [
        # every member's KL far below target / 2: x0.5 per update, held at the floor
        (10.0, 0.4, 1, 0.4),  # max(0.5 x 0.5, 0.4)
        (10.0, 0.4, 2, 0.4),  # max(0.4 x 0.5, 0.4): no lower than the floor
        (10.0, 0.1, 1, 0.25),  # the floor below the halved value: PPO's rule alone
        (10.0, 0.0, 2, 0.125),  # no floor: 0.5 x 0.5 x 0.5, RLlib's rule
        (1e-9, 0.4, 1, 0.75),  # KL above 2 x target: x1.5, the floor has nothing to do
    ],
)
def test_kl_coeff_min_floors_the_adapted_coefficient(target, floor, updates, expected):
    """PPO's rule (x0.5 below target / 2, x1.5 above 2 target) then max(., kl_coeff_min),
    against the hand-derived coefficients from kl_coeff 0.5."""
    c0 = 0.5
    _, learner, _, episodes = build(
        kl_adaptation="own_step", kl_coeff=c0, kl_target=target, kl_coeff_min=floor
    )
    for _ in range(updates):
        learner.update(episodes=copy.deepcopy(episodes), num_epochs=2, minibatch_size=64)
    coeffs = learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].numpy()
    np.testing.assert_allclose(coeffs, np.full(K, expected), rtol=1e-6)


def test_kl_coeff_min_floors_each_member_on_its_own():
    """One call of the rule with member KLs 0, 1 and 100 against target 1 from 0.5:
    x0.5, x1, x1.5 by hand (0.25, 0.5, 0.75), then the floor 0.3 lifts only the first."""
    cfg = small_depo_config(env=ENV, k=K, kl_coeff=0.5, kl_target=1.0, kl_coeff_min=0.3)
    learner = cfg.build_learner(env=gym.make(ENV))
    learner._update_module_kl_coeff(
        module_id=DEFAULT_MODULE_ID,
        config=learner.config.get_config_for_module(DEFAULT_MODULE_ID),
        kl_loss=np.array([0.0, 1.0, 100.0]),
        kl_target=1.0,
    )
    coeffs = learner.curr_kl_coeffs_per_module[DEFAULT_MODULE_ID].numpy()
    np.testing.assert_allclose(coeffs, [0.3, 0.5, 0.75], rtol=1e-6)


def test_kl_coeff_min_defaults_to_no_floor_and_survives_the_config_round_trips():
    assert DEPOConfig().kl_coeff_min == 0.0
    assert DEPOConfig.paper().kl_coeff_min == 0.0
    assert IPPOConfig().kl_coeff_min == 0.0
    assert DEPOConfig.from_dict({"kl_coeff_min": 0.1}).kl_coeff_min == 0.1
    state = DEPOConfig().environment(ENV).training(kl_coeff_min=0.1).get_state()
    assert DEPOConfig.from_state(dict(state)).kl_coeff_min == 0.1
    old = {k: v for k, v in state.items() if k != "kl_coeff_min"}
    assert DEPOConfig.from_state(old).kl_coeff_min == 0.0  # saved before the setting
    assert not hasattr(ppo_config_like(DEPOConfig().training(kl_coeff_min=0.1)), "kl_coeff_min")


# ---- bad input -------------------------------------------------------------------


@pytest.mark.parametrize(
    "setting, match",
    [
        ({"kl_reference": "behavior"}, "kl_reference='behavior' is unknown"),
        ({"kl_adaptation": "step"}, "kl_adaptation='step' is unknown"),
        ({"kl_window": "first"}, "kl_window='first' is unknown"),
        ({"kl_coeff_min": -0.1}, "kl_coeff_min=-0.1 must be a finite number >= 0"),
        ({"kl_coeff_min": float("inf")}, "kl_coeff_min=inf must be a finite number >= 0"),
        ({"kl_coeff_min": True}, "kl_coeff_min=True must be a finite number >= 0"),
        ({"kl_coeff_min": 0.5}, "kl_coeff_min=0.5 is above kl_coeff=0.2"),
        ({"kl_coeff": -1.0}, "kl_coeff=-1.0 must be a finite number >= 0"),
        (
            {"kl_coeff_min": 0.1, "use_kl_loss": False, "kl_target_schedule": None},
            "kl_coeff_min=0.1 has no effect with use_kl_loss=False",
        ),
        ({"grad_clip_scope": "actor"}, "grad_clip_scope='actor' is unknown"),
        ({"bounded_diversity": "yes"}, "bounded_diversity='yes' must be True or False"),
    ],
)
def test_bad_remedy_settings_are_refused_with_the_fix(setting, match):
    with pytest.raises(ValueError, match=match):
        DEPOConfig().environment(ENV).training(**setting).validate()


def test_ippo_refuses_a_bad_kl_coeff_min_as_depo_does():
    with pytest.raises(ValueError, match="kl_coeff_min=-0.1 must be a finite number >= 0"):
        IPPOConfig().environment(ENV).training(kl_coeff_min=-0.1).validate()


def test_unknown_observation_filter_is_refused():
    with pytest.raises(ValueError, match="observation_filter='Whiten' is not supported"):
        DEPOConfig().environment(ENV).env_runners(observation_filter="Whiten").validate()


def test_diagnostics_are_logged_for_every_member():
    _, learner, _, episodes = build(use_diversity=False)
    results = learner.update(episodes=copy.deepcopy(episodes), num_epochs=1, minibatch_size=300)[
        DEFAULT_MODULE_ID
    ]
    for name in (MEMBER_SPREAD, MEANS_OUT_OF_BOUNDS):
        assert name in results and f"member_0/{name}" in results
    assert float(results[MEMBER_SPREAD].peek()) > 0.0


def test_action_std_is_each_members_exploration_noise():
    """ACTION_STD is exp(log_std_k) averaged over the action dims, per member, against
    numpy on distinct stds (a mean of log_std, or one std for all members, would
    fail)."""
    _, learner, _, episodes = build(use_diversity=False)
    module = module_of(learner)
    with torch.no_grad():
        module.log_std.copy_(torch.linspace(-1.5, 0.5, module.log_std.numel()).reshape(K, -1))
    ref = np.exp(module.log_std.detach().double().numpy()).mean(axis=1)
    batch = connector_batch(learner, episodes)
    np.testing.assert_allclose(loss_stats(learner, batch)[ACTION_STD], ref, rtol=1e-6)
