"""A short DEPO training run that prints its progress per iteration.

    python -m rllib_depo.quickstart                      # Hopper-v5, 5 iterations
    python -m rllib_depo.quickstart --env Walker2d-v5 --iterations 10

Small settings so it finishes in a few minutes on a laptop CPU; the paper's
settings are DEPOConfig's defaults.
"""

import argparse
import time

from rllib_depo.depo import (
    DIVERSITY_REWARD_MEAN,
    ENSEMBLE_EVAL,
    EPISODE_RETURN_MEAN,
    OBJECTIVE_SIMILARITY,
    DEPOConfig,
    member_key,
)


def main(argv=None):
    p = argparse.ArgumentParser(description="Train DEPO for a few iterations and print progress.")
    p.add_argument("--env", default="Hopper-v5", help="gymnasium env id (default Hopper-v5)")
    p.add_argument("--iterations", type=int, default=5, help="training iterations (default 5)")
    p.add_argument("--num-policies", type=int, default=5, help="ensemble size K (default 5)")
    p.add_argument("--train-batch-size", type=int, default=2000, help="env steps per iteration")
    p.add_argument("--num-env-runners", type=int, default=0)
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs for ray.init (default 2)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.iterations < 1:
        p.error(f"--iterations {args.iterations} must be >= 1")

    import ray

    config = (
        DEPOConfig()
        .environment(args.env)
        .env_runners(num_env_runners=args.num_env_runners)
        .training(
            num_policies=args.num_policies,
            train_batch_size=args.train_batch_size,
            minibatch_size=min(256, args.train_batch_size),
            num_epochs=10,
            lr=3e-4,
        )
        .rl_module(model_config={"fcnet_hiddens": [64, 64]})
        .evaluation(evaluation_interval=args.iterations, evaluation_duration=3)
        .debugging(seed=args.seed)
    )
    ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    algo = config.build_algo()
    start = time.time()
    try:
        for _ in range(args.iterations):
            r = algo.train()
            runners = r["env_runners"]
            learner = r["learners"]["default_policy"]
            members = [runners.get(member_key(k, EPISODE_RETURN_MEAN), float("nan")) for k in range(args.num_policies)]
            print(
                f"iter {r['training_iteration']:3d}  {time.time() - start:6.1f} s  "
                f"env steps {r['num_env_steps_sampled_lifetime']:7.0f}  "
                f"return {runners.get(EPISODE_RETURN_MEAN, float('nan')):8.1f}  "
                f"best member {max(members):8.1f}  "
                f"diversity {learner[DIVERSITY_REWARD_MEAN]:.4f}  "
                f"cos(g_t,g_d) {learner[OBJECTIVE_SIMILARITY]:+.3f}",
                flush=True,
            )
            if ENSEMBLE_EVAL in r.get("evaluation", {}):
                ev = r["evaluation"]
                scores = "  ".join(
                    f"member_{k} {ev[f'member_{k}'][EPISODE_RETURN_MEAN]:.1f}" for k in range(args.num_policies)
                )
                print(f"evaluation: ensemble (Eq. 6) {ev[ENSEMBLE_EVAL][EPISODE_RETURN_MEAN]:.1f}  {scores}")
    finally:
        algo.stop()
        ray.shutdown()


if __name__ == "__main__":
    main()
