"""Throughput benchmark: RLlib PPO and DEPO side by side in one run.

Iterations of the two alternate, so both see the same machine state. Both
algorithms use the same env, env runners, env copies per runner, train
batch, minibatch, epochs and 256x256 ReLU networks (the paper's settings by
default). Per iteration it prints sampling seconds, learner seconds and the
whole iteration, then the medians and DEPO/PPO ratios. Absolute times depend on
the machine; compare ratios measured in the same run.

    python benchmarks/throughput.py                      # paper settings, Hopper-v5
    python benchmarks/throughput.py --iterations 2 --train-batch-size 2000
"""

import argparse
import statistics
import sys
import time

import ray

from rllib_depo import DEPOConfig, ppo_config_like


def make_configs(args):
    depo = (
        DEPOConfig()
        .environment(args.env)
        .env_runners(num_env_runners=args.num_env_runners, num_envs_per_env_runner=args.num_envs)
        .training(
            num_policies=args.num_policies,
            train_batch_size=args.train_batch_size,
            minibatch_size=args.minibatch_size,
            num_epochs=args.num_epochs,
        )
        .rl_module(model_config={"fcnet_hiddens": [256, 256], "fcnet_activation": "relu"})
        .debugging(seed=args.seed)
    )
    # PPO with DEPO's networks (one member's) and hyper-parameters.
    return {"PPO": ppo_config_like(depo), "DEPO": depo}


class _Stopwatch:
    """Wraps a callable and adds up the wall-clock seconds spent in it.

    RLlib's own ``result["timers"]`` are exponential moving averages over
    iterations, so they cannot give one iteration's time.
    """

    def __init__(self, fn):
        self.fn = fn
        self.seconds = 0.0

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start

    def take(self):
        seconds, self.seconds = self.seconds, 0.0
        return seconds


class _Timed:
    """One algorithm with stopwatches on its sampling and learner calls."""

    def __init__(self, name, config):
        self.name = name
        self.algo = config.build_algo()
        # Both training steps sample through `synchronous_parallel_sample` and
        # learn through `learner_group.update`.
        self.module = sys.modules[type(self.algo).training_step.__module__]
        self.original_sampler = self.module.synchronous_parallel_sample
        self.sampler = _Stopwatch(self.original_sampler)
        self.learner = _Stopwatch(self.algo.learner_group.update)
        self.algo.learner_group.update = self.learner
        self.rows = []

    def iterate(self, i):
        self.module.synchronous_parallel_sample = self.sampler
        try:
            start = time.perf_counter()
            result = self.algo.train()
            total = time.perf_counter() - start
        finally:
            self.module.synchronous_parallel_sample = self.original_sampler
        row = {
            "sample_s": self.sampler.take(),
            "learn_s": self.learner.take(),
            "total_s": total,
            "steps": result["env_runners"]["num_env_steps_sampled"],
        }
        self.rows.append(row)
        print(
            f"{self.name:5s} iter {i}: sample {row['sample_s']:7.2f} s  learn {row['learn_s']:7.2f} s  "
            f"total {row['total_s']:7.2f} s  ({row['steps']:.0f} env steps)",
            flush=True,
        )

    def medians(self):
        # The first iteration includes warm-up; leave it out when there are more.
        used = self.rows[1:] if len(self.rows) > 1 else self.rows
        return {key: statistics.median(r[key] for r in used) for key in used[0]}


def measure_interleaved(configs, iterations):
    """Alternates one iteration of each algorithm, so both see the same machine state."""
    timed = [_Timed(name, cfg) for name, cfg in configs.items()]
    try:
        for i in range(iterations):
            for t in timed:
                t.iterate(i)
    finally:
        for t in timed:
            t.algo.stop()
    return {t.name: t.medians() for t in timed}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--iterations", type=int, default=3, help="training iterations per algorithm (default 3)")
    p.add_argument("--num-policies", type=int, default=5, help="DEPO ensemble size K (default 5)")
    p.add_argument("--num-env-runners", type=int, default=1)
    p.add_argument("--num-envs", type=int, default=5, help="env copies per env runner (a multiple of K)")
    p.add_argument("--train-batch-size", type=int, default=10000)
    p.add_argument("--minibatch-size", type=int, default=1024)
    p.add_argument("--num-epochs", type=int, default=20)
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs given to ray.init (default 2)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.iterations < 1:
        p.error(f"--iterations {args.iterations} must be >= 1")

    ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        medians = measure_interleaved(make_configs(args), args.iterations)
    finally:
        ray.shutdown()
    ppo, depo = medians["PPO"], medians["DEPO"]
    print()
    print(
        f"{args.env}, batch {args.train_batch_size}, minibatch {args.minibatch_size}, "
        f"{args.num_epochs} epochs, K={args.num_policies}, {args.num_env_runners} env runner(s) x "
        f"{args.num_envs} envs; medians over iterations 2..{args.iterations}"
    )
    print(f"{'':8s}{'PPO':>10s}{'DEPO':>10s}{'DEPO/PPO':>10s}")
    speed = lambda m: m["steps"] / m["sample_s"]  # noqa: E731
    print(f"{'sample/s':8s}{speed(ppo):10.0f}{speed(depo):10.0f}{speed(depo) / speed(ppo):9.2f}x  (env steps per second)")
    for key, label in [("learn_s", "learn s"), ("total_s", "iter s")]:
        print(f"{label:8s}{ppo[key]:10.2f}{depo[key]:10.2f}{depo[key] / ppo[key]:9.2f}x")


if __name__ == "__main__":
    main()
