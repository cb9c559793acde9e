"""How often each network's gradient clip binds early in a study run.

Trains one variant of the learning study (``benchmarks/learning.py``'s ``VARIANTS``, its
settings and env) for a few iterations and prints, per iteration, the mean over members of
``member_{k}/critic_grad_norm`` and ``member_{k}/actor_grad_norm``: each network's global
gradient norm before clipping, a mean over the iteration's minibatches. Then how many
iterations have a mean above the clip (``grad_clip``, 10 in the study). A diagnostic, not a
test; numbers depend on the seed.

    python benchmarks/grad_norms.py --env Hopper --variant depo-default-clipnet --iterations 40
    python benchmarks/grad_norms.py --env Walker2d --variant depo-default-clipnet-retscale
"""

import argparse
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import learning  # noqa: E402  (the study's variants and settings)


def member_mean(learner_results: dict, key: str) -> float:
    """Mean over members of ``member_{k}/{key}``."""
    values = [v for k, v in learner_results.items() if k.endswith("/" + key)]
    if not values:
        raise KeyError(f"no member_k/{key} in the learner results (a DEPO or IPPO variant?)")
    return float(sum(values) / len(values))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Hopper", help="Hopper or Walker2d (the study's -v5 tasks)")
    p.add_argument("--variant", default="depo-default-clipnet", choices=sorted(learning.VARIANTS))
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write [[iteration, critic, actor], ...] here")
    args = p.parse_args(argv)
    if learning.VARIANTS[args.variant][0] == "PPO":
        p.error(f"--variant {args.variant} is PPO, which logs no per-member norms; pick a DEPO one")

    import ray
    from ray.rllib.core import DEFAULT_MODULE_ID

    from rllib_depo.names import ACTOR_GRAD_NORM, CRITIC_GRAD_NORM

    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    config = learning.make_config(args.env, args.variant, None).debugging(seed=args.seed)
    clip = config.grad_clip
    algo = config.build_algo()
    rows = []
    for _ in range(args.iterations):
        result = algo.train()
        learner = result["learners"][DEFAULT_MODULE_ID]
        rows.append(
            [
                result["training_iteration"],
                member_mean(learner, CRITIC_GRAD_NORM),
                member_mean(learner, ACTOR_GRAD_NORM),
            ]
        )
        print("iteration %d: critic %.2f, actor %.3f" % tuple(rows[-1]), flush=True)
    algo.stop()
    for i, name in ((1, "critic"), (2, "actor")):
        norms = [r[i] for r in rows]
        print(
            f"{args.env} {args.variant}: {name} norm above the clip ({clip}) in "
            f"{sum(n > clip for n in norms)} of {len(norms)} iterations; min "
            f"{min(norms):.2f}, median {statistics.median(norms):.2f}, max {max(norms):.2f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
