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
    python benchmarks/learning.py --num-cpus 6             # the 3 seeds at once (see below)
    python benchmarks/learning.py --report-only            # table + curves from what has finished
    python benchmarks/learning.py --envs Hopper --algos DEPO PPO --num-seeds 1 --steps 100000

A trial asks Ray for 2 CPUs (the learner and its env runner), but it samples and
learns in turn, so it keeps about one core busy. ``--num-cpus 6`` on a 2-core
machine lets Tune run the 3 seeds of an experiment at once. Each trial keeps its
own seed and processes and nothing in training depends on wall time, so only the
speed should change (not checked bit for bit). Measured on 2 cores:
two Hopper IPPO trials at once ran 18 s per iteration each, against 17 s for one
alone, so 1.9x the env steps per second. Three Walker2d DEPO trials at once ran
40 s per iteration each; one Hopper DEPO trial alone ran 17 s, so DEPO gains less.

Writes ``{storage}/learning.md`` (mean +- std over seeds of the final
evaluation: ensemble / elite / median / members for DEPO and IPPO, the policy
for PPO) and ``{storage}/learning_{env}.png`` (`rllib-depo plot` of the env's
experiments).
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


def _last_steps(trial_dir) -> int:
    """Env steps of a trial's last result (0 if it has none)."""
    steps = 0
    path = os.path.join(trial_dir, "result.json")
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    steps = json.loads(line).get("num_env_steps_sampled_lifetime", steps)
                except json.JSONDecodeError:
                    continue
    return steps


def final_evaluation(trial_dir, episodes):
    """Scores of a finished trial's last checkpoint, with `rllib-depo evaluate`'s code:
    one env copy (unbiased episode counting), deterministic, ``episodes`` episodes per
    policy: every member and aggregation for DEPO / IPPO, the policy for PPO. Cached in
    ``final_evaluation.json`` next to the trial's results."""
    cache = os.path.join(trial_dir, "final_evaluation.json")
    if os.path.exists(cache):
        with open(cache) as f:
            cached = json.load(f)
        if cached.get("episodes") == episodes:
            return cached["scores"]
    from rllib_depo.checkpoint_eval import CheckpointPolicy
    from rllib_depo.depo import AGGREGATIONS, EVAL_AGGREGATIONS

    ckpt = sorted(glob.glob(os.path.join(trial_dir, "checkpoint_*")))[-1]
    policy = CheckpointPolicy(ckpt, seed=10_000)  # evaluation episodes unseen in training
    try:
        if policy.is_depo:
            runs = policy.select_members(episodes)
            scores = {r.policy: r.mean for r in runs}
            for agg, name in zip(AGGREGATIONS, EVAL_AGGREGATIONS):
                scores[name] = policy.run(episodes, aggregation=agg).mean
        else:
            scores = {"policy": policy.run(episodes).mean}
    finally:
        policy.close()
    with open(cache, "w") as f:
        json.dump({"episodes": episodes, "checkpoint": os.path.basename(ckpt), "scores": scores}, f)
    return scores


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
                trial_dir = os.path.dirname(trial)
                steps = _last_steps(trial_dir)
                if steps < args.steps or not glob.glob(os.path.join(trial_dir, "checkpoint_*")):
                    in_progress.append(f"{os.path.basename(trial_dir)}: {steps} of {args.steps} env steps")
                    continue
                done += 1
                scores = final_evaluation(trial_dir, args.final_episodes)
                members = [v for k, v in scores.items() if k.startswith("member_")]
                if members:
                    for key in ("ensemble", "elite", "median"):
                        cols[key].append(scores[key])
                    cols["mean"].append(sum(members) / len(members))
                    cols["best"].append(max(members))
                else:
                    cols["ppo"].append(scores["policy"])
            rows.append(
                f"| {env}-v5 | {algo} | {done}/{args.num_seeds} | "
                + " | ".join(_mean_std(cols[k]) for k in ("ensemble", "elite", "median", "mean", "best", "ppo"))
                + " |"
            )
    text = [
        f"Learning benchmark: {args.steps} env steps per run, seeds 0..{args.num_seeds - 1}. Final scores: the last "
        f"checkpoint (at the budget) evaluated deterministically, {args.final_episodes} episodes per policy, one env "
        "copy (`rllib-depo evaluate`'s code); mean +- std over finished seeds.",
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
    p.add_argument("--final-episodes", type=int, default=10, help="episodes per policy in the final evaluation of each run's last checkpoint (default 10)")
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
    if args.eval_every < 1 or (args.steps // 10000) % args.eval_every:
        p.error(f"--eval-every {args.eval_every} must divide the {args.steps // 10000} iterations so the last evaluation is at the budget")

    if not args.report_only:
        import ray

        from rllib_depo.experiments import run_experiment, unfinished

        experiments = build_experiments(args)
        ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
        try:
            for exp in experiments:
                start = time.time()
                grid = run_experiment(exp, storage_path=args.storage, checkpoint_freq=args.checkpoint_freq, resume=True)
                print(f"{exp.name}: {time.time() - start:.0f} s", flush=True)
                report(args)  # keep the table current while the sweep runs
                if unfinished(grid, exp.stop) or grid.errors:
                    # Ctrl-C (Tune stops its trials and returns) or failed trials: stop the
                    # sweep here; the same command continues it.
                    print(f"{exp.name}: trial(s) unfinished or failed; stopping the sweep. Run the same command to continue.", flush=True)
                    return 1
        finally:
            ray.shutdown()
    print(report(args))


if __name__ == "__main__":
    sys.exit(main())
