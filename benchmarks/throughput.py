"""Cost benchmark: RLlib PPO and DEPO side by side in one run.

Iterations of the algorithms alternate, so all see the same machine state. DEPO runs in each
learner precision of ``--precisions`` (fp32 and bf16 autocast), PPO in fp32. All
use the same env, env runners, env copies per runner, train
batch, minibatch, epochs and 256x256 ReLU networks (the paper's settings by
default). Per iteration it prints sampling seconds, learner seconds, the whole
iteration and the learner's peak memory, then the medians and DEPO/PPO ratios.
Absolute times depend on the machine; compare ratios measured in the same run.

``--sweep`` repeats the comparison for K = 1, 3, 5, 10 (1 env runner, K env
copies) and for 0, 1, 2 env runners (K = 5), and prints how DEPO's costs grow.

Peak learner memory is measured apart from the timings, in a fresh process per
algorithm (so neither reuses memory the other's allocator cached): the learner
runs in that process (``num_learners=0``) and a thread samples its resident set
size every 5 ms during the first ``learner_group.update``; the peak above the
RSS before the update (activations, gradients, temporaries) is reported next to
the exact bytes of the learner's parameters and optimizer state.

    python benchmarks/throughput.py                      # paper settings, Hopper-v5, K=5, fp32 + bf16
    python benchmarks/throughput.py --num-gpus-per-learner 1   # learner on a GPU (benchmarks/gpu_check.sh)
    python benchmarks/throughput.py --sweep              # K and env-runner scaling
    python benchmarks/throughput.py --mechanisms default # DEPOConfig()'s mechanisms
    python benchmarks/throughput.py --iterations 2 --train-batch-size 2000
    python benchmarks/throughput.py --profile            # where the learner's time goes

``--profile`` times one learner update per algorithm without the profiler and then
profiles the next one with ``torch.profiler`` (the learner runs in this process), and
prints where the update's wall time goes: the self CPU time of the matmuls, fused
Adam, copies / casts / concatenations, every other torch op, the autograd engine's
and other scopes' own time, and what is left outside any torch op (Python: RLlib's
connectors and batching, DEPO's loss code). With a GPU learner the op times are the
host's (launch) time, not the kernels'.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

import ray

from rllib_depo import DEPOConfig, ppo_config_like


def depo_name(precision: str) -> str:
    return "DEPO" if precision == "fp32" else f"DEPO-{precision}"


def default_mechanisms() -> dict:
    """DEPOConfig()'s own settings (those PPO lacks) where they differ from the paper's:
    ``--mechanisms default`` times what a user of the defaults runs, at the paper's sizes."""
    from rllib_depo.baselines import depo_own_settings
    from rllib_depo.depo import DEFAULT_TRAINING, PAPER_TRAINING

    own = depo_own_settings(DEFAULT_TRAINING)
    return {k: v for k, v in own.items() if PAPER_TRAINING.get(k) != v}


def make_configs(args):
    """PPO (fp32, RLlib's) and DEPO in each of ``args.precisions``, same settings."""
    configs = {}
    mechanisms = default_mechanisms() if args.mechanisms == "default" else {}
    for precision in args.precisions:
        depo = (
            # The paper's DEPO (its mechanisms, or with --mechanisms default DEPOConfig()'s;
            # filter off either way), sizes from the arguments.
            DEPOConfig.paper()
            .training(**mechanisms)
            .environment(args.env)
            .env_runners(
                num_env_runners=args.num_env_runners, num_envs_per_env_runner=args.num_envs
            )
            .training(
                num_policies=args.num_policies,
                train_batch_size=args.train_batch_size,
                minibatch_size=args.minibatch_size,
                num_epochs=args.num_epochs,
            )
            .learners(num_gpus_per_learner=args.num_gpus_per_learner, learner_precision=precision)
            .rl_module(model_config={"fcnet_hiddens": [256, 256], "fcnet_activation": "relu"})
            .debugging(seed=args.seed)
        )
        if not configs:
            # PPO with DEPO's networks (one member's) and hyper-parameters, in fp32.
            configs["PPO"] = ppo_config_like(depo)
        configs[depo_name(precision)] = depo
    return configs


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


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _PeakMemory:
    """Wraps a callable; records the peak RSS above the RSS at the call's start."""

    def __init__(self, fn, interval_s=0.005):
        self.fn = fn
        self.interval_s = interval_s
        self.peak = 0

    def __call__(self, *args, **kwargs):
        base = _rss_bytes()
        peak = [base]
        done = threading.Event()

        def sample():
            while not done.wait(self.interval_s):
                peak[0] = max(peak[0], _rss_bytes())

        thread = threading.Thread(target=sample, daemon=True)
        thread.start()
        try:
            return self.fn(*args, **kwargs)
        finally:
            done.set()
            thread.join()
            peak[0] = max(peak[0], _rss_bytes())
            self.peak = max(self.peak, peak[0] - base)

    def take(self):
        peak, self.peak = self.peak, 0
        return peak


def _state_bytes(learner) -> int:
    """Bytes of the learner's parameters and optimizer state (exact)."""
    import torch

    params = [p for m in learner.module.values() for p in m.parameters()]
    total = sum(p.numel() * p.element_size() for p in params)
    for opt in learner._named_optimizers.values():
        for state in opt.state.values():
            total += sum(v.numel() * v.element_size() for v in state.values() if torch.is_tensor(v))
    return total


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


ROWS = [
    ("sample/s", lambda m: m["steps"] / m["sample_s"], "{:10.0f}", "env steps per second"),
    ("learn s", lambda m: m["learn_s"], "{:10.2f}", "learner seconds per iteration"),
    ("iter s", lambda m: m["total_s"], "{:10.2f}", "seconds per iteration"),
    (
        "peak MB",
        lambda m: m["peak_mb"],
        "{:10.0f}",
        "learner peak RSS above its start, first update",
    ),
    ("state MB", lambda m: m["state_mb"], "{:10.1f}", "learner parameters + Adam state"),
]


def print_comparison(title, medians):
    """PPO's figures, then each DEPO variant's and its ratio to PPO's."""
    ppo = medians["PPO"]
    names = [n for n in medians if n != "PPO"]
    print()
    print(title)
    print(f"{'':9s}{'PPO':>10s}" + "".join(f"{n:>11s}{n + '/PPO':>14s}" for n in names))
    for label, get, fmt, meaning in ROWS:
        a = get(ppo)
        cells = ""
        for n in names:
            b = get(medians[n])
            cells += f" {fmt.format(b)}{(b / a if a else float('nan')):13.2f}x"
        print(f"{label:9s}{fmt.format(a)}{cells}  ({meaning})", flush=True)


def memory_probe(args):
    """In this (fresh) process: one iteration of ``args.memory_probe``; print its learner memory."""
    config = make_configs(args)[args.memory_probe]
    algo = config.build_algo()
    try:
        probe = _PeakMemory(algo.learner_group.update)
        algo.learner_group.update = probe
        algo.train()
        peak = probe.take()
        state = _state_bytes(algo.learner_group._learner)
    finally:
        algo.stop()
    print("MEMORY " + json.dumps({"peak_mb": peak / 2**20, "state_mb": state / 2**20}), flush=True)


def measure_memory(a):
    """Learner memory of PPO and each DEPO variant, each in a fresh process with the same settings."""
    out = {}
    for name in make_configs(a):
        cmd = [sys.executable, os.path.abspath(__file__), "--memory-probe", name, "--env", a.env]
        for opt in (
            "num_policies",
            "num_env_runners",
            "num_envs",
            "train_batch_size",
            "minibatch_size",
            "num_epochs",
            "num_cpus",
            "seed",
            "num_gpus_per_learner",
            "mechanisms",
        ):
            cmd += ["--" + opt.replace("_", "-"), str(getattr(a, opt))]
        cmd += ["--precisions", *a.precisions]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        line = [l for l in proc.stdout.splitlines() if l.startswith("MEMORY ")]
        if proc.returncode or not line:
            raise RuntimeError(f"memory probe for {name} failed:\n{proc.stderr[-3000:]}")
        out[name] = json.loads(line[-1][len("MEMORY ") :])
    return out


MATMUL_OPS = {"aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm", "aten::addbmm"}
ADAM_OPS = {"aten::_fused_adam_", "aten::_fused_adamw_"}
COPY_OPS = {"aten::copy_", "aten::_to_copy", "aten::cat", "aten::clone", "aten::contiguous"}
PROFILE_KINDS = ("matmul", "adam", "copy/cast/cat", "other ops", "engine/scopes", "outside ops")


def op_breakdown(key_averages, wall_s):
    """Seconds of one update by kind, from ``torch.profiler``'s ``key_averages()``.

    Self times do not overlap, so they add up to the time covered by profiled
    events; the rest of ``wall_s`` ran outside any torch op. Also returns the
    number of aten op calls.
    """
    seconds = dict.fromkeys(PROFILE_KINDS, 0.0)
    calls = 0
    for e in key_averages:
        s = e.self_cpu_time_total / 1e6
        if not e.key.startswith("aten::"):
            seconds["engine/scopes"] += s
            continue
        calls += e.count
        if e.key in MATMUL_OPS:
            seconds["matmul"] += s
        elif e.key in ADAM_OPS:
            seconds["adam"] += s
        elif e.key in COPY_OPS:
            seconds["copy/cast/cat"] += s
        else:
            seconds["other ops"] += s
    seconds["outside ops"] = max(wall_s - sum(seconds.values()), 0.0)
    return seconds, calls


def profile_learners(args):
    """One unprofiled and one profiled learner update of PPO and each DEPO precision."""
    import torch

    minibatches = args.num_epochs * -(-args.train_batch_size // args.minibatch_size)
    print(
        f"{args.env}, batch {args.train_batch_size}, minibatch {args.minibatch_size}, "
        f"{args.num_epochs} epochs (~{minibatches} minibatches), K={args.num_policies}, "
        f"{args.mechanisms} mechanisms; the third iteration's learner update, profiled",
        flush=True,
    )
    header = f"{'':11s}{'update s':>9s}{'profiled':>9s}" + "".join(
        f"{k:>15s}" for k in PROFILE_KINDS
    )
    rows = []
    for name, config in make_configs(args).items():
        algo = config.build_algo()
        try:
            learner = _Stopwatch(algo.learner_group.update)
            algo.learner_group.update = learner
            algo.train()  # warm-up
            learner.take()
            algo.train()
            plain = learner.take()
            with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
                algo.train()
            profiled = learner.take()
            averages = prof.key_averages()
            seconds, calls = op_breakdown(averages, profiled)
        finally:
            algo.stop()
        top = sorted(
            (e for e in averages if e.key.startswith("aten::") and e.key not in MATMUL_OPS),
            key=lambda e: -e.self_cpu_time_total,
        )[:8]
        print(
            f"{name}: the largest ops besides matmuls (self CPU s, calls): "
            + ", ".join(f"{e.key[6:]} {e.self_cpu_time_total / 1e6:.2f} ({e.count})" for e in top),
            flush=True,
        )
        rows.append(
            f"{name:11s}{plain:9.2f}{profiled:9.2f}"
            + "".join(
                f"{seconds[k]:9.2f} {100 * seconds[k] / profiled:4.0f}%" for k in PROFILE_KINDS
            )
            + f"   {calls / minibatches:.0f} aten calls / minibatch"
        )
        print(rows[-1], flush=True)
    print("\nSeconds (and share of the profiled update) by kind:")
    print(header)
    for row in rows:
        print(row)


def run_one(args, num_policies, num_env_runners):
    a = argparse.Namespace(**vars(args))
    a.num_policies, a.num_env_runners = num_policies, num_env_runners
    a.num_envs = args.num_envs if not args.sweep else num_policies
    medians = measure_interleaved(make_configs(a), args.iterations)
    for name, mem in measure_memory(a).items():
        medians[name].update(mem)
    print_comparison(
        f"{args.env}, batch {args.train_batch_size}, minibatch {args.minibatch_size}, {args.num_epochs} epochs, "
        f"K={num_policies}, {num_env_runners} env runner(s) x {a.num_envs} envs, {args.mechanisms} "
        "mechanisms; medians over iterations "
        f"2..{args.iterations}",
        medians,
    )
    return medians


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument(
        "--iterations", type=int, default=3, help="training iterations per algorithm (default 3)"
    )
    p.add_argument("--num-policies", type=int, default=5, help="DEPO ensemble size K (default 5)")
    p.add_argument("--num-env-runners", type=int, default=1)
    p.add_argument(
        "--num-envs", type=int, default=5, help="env copies per env runner (a multiple of K)"
    )
    p.add_argument("--train-batch-size", type=int, default=10000)
    p.add_argument("--minibatch-size", type=int, default=1024)
    p.add_argument("--num-epochs", type=int, default=20)
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs given to ray.init (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--sweep",
        action="store_true",
        help="K = 1, 3, 5, 10 (1 env runner, K envs) and 0, 1, 2 env runners (K = 5)",
    )
    p.add_argument(
        "--precisions",
        nargs="+",
        choices=["fp32", "bf16"],
        default=["fp32", "bf16"],
        help="DEPO learner precisions to compare with fp32 PPO (default fp32 bf16; bf16 is "
        "left out with a note where the learner device has no native bf16)",
    )
    p.add_argument(
        "--num-gpus-per-learner", type=float, default=0, help="GPUs per learner (default 0: CPU)"
    )
    p.add_argument(
        "--mechanisms",
        choices=["paper", "default"],
        default="paper",
        help="DEPO's mechanisms: the paper's (default; diversity on, own-row critics) or "
        "DEPOConfig()'s (no diversity, critics on the shared batch), at the sizes given",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="profile one learner update per algorithm (see the module docstring); times nothing else",
    )
    p.add_argument("--memory-probe", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.iterations < 1:
        p.error(f"--iterations {args.iterations} must be >= 1")
    if "bf16" in args.precisions:
        import torch

        from rllib_depo.torch.depo_torch_learner import check_precision

        try:
            check_precision("bf16", torch.device("cuda" if args.num_gpus_per_learner else "cpu"))
        except ValueError as e:
            print(f"bf16 left out: {e}", flush=True)
            args.precisions = [x for x in args.precisions if x != "bf16"]

    # PPO's and every DEPO precision's env runners are alive at once (they take turns):
    # give Ray enough logical CPUs for all the sets, whatever the cores (with one CPU
    # short, the last algorithm's env runner never starts and the run hangs).
    runners = 2 if args.sweep else args.num_env_runners
    algorithms = 1 + len(args.precisions)
    ray.init(
        address="local",
        num_cpus=max(args.num_cpus, algorithms * runners),
        include_dashboard=False,
        log_to_driver=False,
    )
    try:
        if args.memory_probe:
            memory_probe(args)
            return
        if args.profile:
            profile_learners(args)
            return
        if not args.sweep:
            run_one(args, args.num_policies, args.num_env_runners)
            return
        by_k = {k: run_one(args, k, 1) for k in (1, 3, 5, 10)}
        by_runners = {n: run_one(args, 5, n) for n in (0, 1, 2)}
    finally:
        ray.shutdown()
    for name in [depo_name(x) for x in args.precisions]:
        print(
            f"\n{name}'s cost against K (1 env runner x K envs), {name}/PPO ratios measured side by side:"
        )
        print(
            f"{'K':>3s}{'learn s':>9s}{'/K':>7s}{'learn x':>9s}{'iter x':>8s}{'sample x':>10s}{'peak MB':>9s}{'state MB':>9s}"
        )
        for k, m in by_k.items():
            d, q = m[name], m["PPO"]
            print(
                f"{k:3d}{d['learn_s']:9.2f}{d['learn_s'] / k:7.2f}{d['learn_s'] / q['learn_s']:8.2f}x{d['total_s'] / q['total_s']:7.2f}x"
                f"{(d['steps'] / d['sample_s']) / (q['steps'] / q['sample_s']):9.2f}x{d['peak_mb']:9.0f}{d['state_mb']:9.1f}"
            )
        t = {k: m[name]["learn_s"] for k, m in by_k.items()}
        print(
            f"learner time K=10 / K=5: {t[10] / t[5]:.2f} (linear: 2.00); K=5 / K=1: {t[5] / t[1]:.2f} (linear: 5.00)"
        )
        print(f"\n{name} against env runners (K = 5):")
        print(f"{'runners':>8s}{'sample/s':>10s}{'sample x':>10s}{'iter s':>8s}{'iter x':>8s}")
        for n, m in by_runners.items():
            d, q = m[name], m["PPO"]
            sd, sq = d["steps"] / d["sample_s"], q["steps"] / q["sample_s"]
            print(
                f"{n:8d}{sd:10.0f}{sd / sq:9.2f}x{d['total_s']:8.2f}{d['total_s'] / q['total_s']:7.2f}x"
            )


if __name__ == "__main__":
    main()
