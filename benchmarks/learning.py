"""Learning benchmark: DEPO vs PPO vs IPPO at the same env-step budget and seeds.

Each (env, algorithm) pair is one Tune experiment built from its tuned example
(``tuned_examples/{env}-{algo}.yaml``: the paper's Tables 6 and 7) with only
these changes: the budget (``--steps``), the env runners this machine has
(``--num-env-runners``, default 1, with the same 10,000-step train batch) and
evaluation every ``--eval-every`` iterations (the last one at the budget).
Seeds 0 .. N-1 are the experiment's trials.

The sweep resumes: run the same command again and finished trials are kept,
unfinished ones continue from their last checkpoint (every ``--checkpoint-freq``
iterations), missing experiments start. Ctrl-C (or a session's end) loses at
most the iterations since the last checkpoint.

    python benchmarks/learning.py                          # Hopper + Walker2d, 3 seeds, 500k steps
    python benchmarks/learning.py --report-only            # table + curves from what has finished
    python benchmarks/learning.py --envs Hopper --algos DEPO PPO --num-seeds 1 --steps 100000

Writes ``{storage}/learning.md`` (mean +- std over seeds of the final
evaluation: ensemble / elite / median / members for DEPO and IPPO, the policy
for PPO) and ``{storage}/learning.png`` (`rllib-depo plot` of every experiment).
"""

import argparse
import glob
import json
import math
import os
import platform
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_STORAGE = os.path.join(ROOT, "benchmarks", "results", "learning")


def experiment_name(env: str, algo: str, steps: int) -> str:
    return f"{env.lower()}-{algo.lower()}-{steps // 1000}k"


def build_experiments(args):
    from rllib_depo.experiments import load_experiments, prepare

    out = []
    for env in args.envs:
        for algo in args.algos:
            path = os.path.join(ROOT, "tuned_examples", f"{env.lower()}-{algo.lower()}.yaml")
            ((_, spec),) = load_experiments(path).items()
            overrides = {
                "num_env_runners": args.num_env_runners,
                "evaluation_num_env_runners": 0,
                "evaluation_interval": args.eval_every,
                "evaluation_duration": args.eval_episodes,
            }
            exp = prepare(
                experiment_name(env, algo, args.steps),
                spec,
                path,
                config_overrides=overrides,
                stop_overrides={"num_env_steps_sampled_lifetime": args.steps},
                seed=0,
                num_samples=args.num_seeds,
            )
            out.append(exp)
    return out


# ---- report -------------------------------------------------------------------


def _final(trial_dir):
    """(env steps of the last result, (env steps, evaluation) of the last evaluated result)."""
    from rllib_depo.plotting import evaluated

    last_eval, steps = None, 0
    path = os.path.join(trial_dir, "result.json")
    if not os.path.exists(path):
        return 0, None
    with open(path) as f:
        for line in f:
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            steps = r.get("num_env_steps_sampled_lifetime", steps)
            if evaluated(r):
                last_eval = (steps, r["evaluation"])
    return steps, last_eval


def _score(ev, name):
    entry = ev.get(name) or {}
    return entry.get("episode_return_mean")


def _mean_std(values):
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return "n/a"
    m = sum(values) / len(values)
    s = math.sqrt(sum((v - m) ** 2 for v in values) / len(values))
    return f"{m:.0f} +- {s:.0f}"


def report(args) -> str:
    rows = []
    header = "| env | algorithm | seeds done | ensemble (Eq. 6) | elite | median | mean member | best member | PPO policy |"
    rows.append(header)
    rows.append("|" + " --- |" * 9)
    in_progress = []
    for env in args.envs:
        for algo in args.algos:
            exp_dir = os.path.join(args.storage, experiment_name(env, algo, args.steps))
            cols = {k: [] for k in ("ensemble", "elite", "median", "mean", "best", "ppo")}
            done = 0
            for trial in sorted(glob.glob(os.path.join(exp_dir, "*", "result.json"))):
                steps, final = _final(os.path.dirname(trial))
                if final is None or steps < args.steps:
                    in_progress.append(f"{os.path.basename(os.path.dirname(trial))}: {steps} of {args.steps} env steps")
                    continue
                done += 1
                ev = final[1]
                members = [v["episode_return_mean"] for k, v in ev.items() if k.startswith("member_")]
                if members:
                    cols["ensemble"].append(_score(ev, "ensemble"))
                    cols["elite"].append(_score(ev, "elite"))
                    cols["median"].append(_score(ev, "median"))
                    cols["mean"].append(sum(members) / len(members))
                    cols["best"].append(max(members))
                else:
                    cols["ppo"].append(_score(ev, "env_runners"))
            rows.append(
                f"| {env}-v5 | {algo} | {done}/{args.num_seeds} | "
                + " | ".join(_mean_std(cols[k]) for k in ("ensemble", "elite", "median", "mean", "best", "ppo"))
                + " |"
            )
    text = [
        f"Learning benchmark: {args.steps} env steps per run, seeds 0..{args.num_seeds - 1}, final deterministic "
        f"evaluation ({args.eval_episodes} episodes per policy) at the budget; mean +- std over finished seeds.",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, {args.num_env_runners} env runner(s), Python {platform.python_version()}.",
        f"Command: python benchmarks/learning.py --steps {args.steps} --num-seeds {args.num_seeds} --envs {' '.join(args.envs)} --algos {' '.join(args.algos)}",
        "",
        *rows,
    ]
    if in_progress:
        text += ["", "Not finished yet (the next run of the command continues them):", *[f"- {t}" for t in in_progress]]
    out = "\n".join(text) + "\n"
    os.makedirs(args.storage, exist_ok=True)
    with open(os.path.join(args.storage, "learning.md"), "w") as f:
        f.write(out)
    dirs = [d for d in (os.path.join(args.storage, experiment_name(e, a, args.steps)) for e in args.envs for a in args.algos) if glob.glob(os.path.join(d, "*", "result.json"))]
    if dirs:
        from rllib_depo.plotting import plot_results

        for env in args.envs:
            env_dirs = [d for d in dirs if os.path.basename(d).startswith(env.lower() + "-")]
            if env_dirs:
                plot_results(env_dirs, os.path.join(args.storage, f"learning_{env.lower()}.png"), title=f"{env}-v5, {args.steps} env steps")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", nargs="+", default=["Hopper", "Walker2d"], help="tuned-example envs (default Hopper Walker2d)")
    p.add_argument("--algos", nargs="+", default=["DEPO", "PPO", "IPPO"], help="algorithms (default DEPO PPO IPPO)")
    p.add_argument("--num-seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    p.add_argument("--steps", type=int, default=500_000, help="env-step budget per run (default 500000)")
    p.add_argument("--num-env-runners", type=int, default=1, help="env runners per run (default 1; the paper used 10)")
    p.add_argument("--eval-every", type=int, default=10, help="evaluate every N iterations (default 10 = 100k steps)")
    p.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluated policy (default 5)")
    p.add_argument("--checkpoint-freq", type=int, default=5, help="checkpoint every N iterations (default 5)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs for Ray (default: all)")
    p.add_argument("--storage", default=DEFAULT_STORAGE, help=f"results folder (default {DEFAULT_STORAGE})")
    p.add_argument("--report-only", action="store_true", help="write the table and curves from existing results; train nothing")
    args = p.parse_args(argv)
    for env in args.envs:
        for algo in args.algos:
            if not os.path.exists(os.path.join(ROOT, "tuned_examples", f"{env.lower()}-{algo.lower()}.yaml")):
                p.error(f"no tuned example tuned_examples/{env.lower()}-{algo.lower()}.yaml (envs: Hopper Walker2d HalfCheetah Ant Humanoid; algos: DEPO PPO IPPO)")
    if args.steps % 10000:
        p.error(f"--steps {args.steps} must be a multiple of the 10000-step train batch")
    if (args.steps // 10000) % args.eval_every:
        p.error(f"--eval-every {args.eval_every} must divide the {args.steps // 10000} iterations so the last evaluation is at the budget")

    if not args.report_only:
        import ray

        from rllib_depo.experiments import run_experiment

        experiments = build_experiments(args)
        ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
        try:
            for exp in experiments:
                start = time.time()
                grid = run_experiment(exp, storage_path=args.storage, checkpoint_freq=args.checkpoint_freq, num_samples=args.num_seeds, resume=True)
                print(f"{exp.name}: {time.time() - start:.0f} s", flush=True)
                report(args)  # keep the table current while the sweep runs
                unfinished = [r for r in grid if (r.metrics or {}).get("num_env_steps_sampled_lifetime", 0) < args.steps]
                if unfinished:
                    # Ctrl-C (Tune stops its trials and returns) or failed trials: stop the
                    # sweep here; the same command continues it.
                    print(f"{exp.name}: {len(unfinished)} trial(s) unfinished; stopping the sweep. Run the same command to continue.", flush=True)
                    return 1
        finally:
            ray.shutdown()
    print(report(args))


if __name__ == "__main__":
    sys.exit(main())
