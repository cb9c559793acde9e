# A small DEPO example that learns within minutes on a laptop CPU (README's main command).
# InvertedPendulum-v5, K=5 members with 64x64 networks, 2,000 env steps per iteration,
# DEPO's defaults otherwise (DEPOConfig()).
# Measured on 2 CPU cores (README's main command in a fresh venv, 2026-12-22, AMD EPYC,
# DEPOConfig() with separate gradient clips): the Eq. 6 ensemble's deterministic
# evaluation return (max 1000) was 1000 after 5, 10, 15 and 20 iterations (40k env steps,
# 247 s, much of it the 4 evaluations: 6 policies x 5 episodes each), while the members'
# training returns after 10 were at most 460. (2026-12-16, Intel Xeon, the defaults then:
# 164 / 1000 / 1000 / 1000, 400 s.)
# tests/test_learning.py checks >= 500 within 30 iterations with these settings.
# Run: rllib-depo train file tuned_examples/inverted-pendulum-depo.yaml
inverted-pendulum-depo:
  env: InvertedPendulum-v5
  run: DEPO
  stop:
    training_iteration: 20
  config:
    num_policies: 5
    num_env_runners: 0
    train_batch_size: 2000
    minibatch_size: 128
    num_epochs: 10
    lr: 0.0003
    lambda: 0.95
    model_config: {fcnet_hiddens: [64, 64]}
    evaluation_interval: 5
    evaluation_duration: 5
    evaluation_num_env_runners: 0
    seed: 0
