"""The ``rllib-depo`` command (also ``python -m rllib_depo``).

    rllib-depo train file tuned_examples/inverted-pendulum-depo.yaml --stop '{"training_iteration": 5}'
    rllib-depo evaluate ~/ray_results/pendulum-depo/DEPO_.../checkpoint_000004 --episodes 10
    rllib-depo plot ~/ray_results/hopper-depo ~/ray_results/hopper-ppo -o curves.png
    rllib-depo keys DEPO

Mistakes in what the user gave (a file, a key, a checkpoint, an env id) print one
message and exit with status 2; a trial that fails during training exits with 1, an
interrupted run (Ctrl-C) with 130.
"""

import argparse
import os
import sys
from typing import List, Optional

from rllib_depo.tools.errors import UserInputError

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
# The command's name in messages: `rllib-depo`, or `rllib` (see `rllib_main`).
PROG = "rllib-depo"


def _add_train(sub):
    p = sub.add_parser(
        "train",
        help="run an RLlib-style YAML tuned example through Tune",
        description=(
            "Run every experiment of an RLlib-style tuned-example YAML file "
            "(`name: {env, run, stop, config}`) with Ray Tune, printing one progress line "
            "per iteration: time, env steps, training return, best member, evaluation "
            "(ensemble) return and mean diversity. Every key is checked before Ray starts."
        ),
    )
    p.add_argument(
        "source",
        choices=["file"],
        help="where the experiments come from: `file` (a YAML tuned example)",
    )
    p.add_argument("path", help="the YAML file, e.g. tuned_examples/inverted-pendulum-depo.yaml")
    p.add_argument(
        "--stop",
        help="JSON object of stopping criteria merged over the file's, e.g. '{\"training_iteration\": 5}'",
    )
    p.add_argument(
        "--config",
        help="JSON object of config keys merged over the file's, e.g. '{\"num_env_runners\": 0}'",
    )
    p.add_argument(
        "--storage-path", help="where Tune writes results and checkpoints (default ~/ray_results)"
    )
    p.add_argument(
        "--checkpoint-freq",
        type=int,
        default=10,
        help="checkpoint every N iterations, and at the end (default 10; 0: only at the end)",
    )
    p.add_argument(
        "--num-samples",
        type=int,
        default=1,
        help="trials per experiment; with a seed, trial i uses seed + i (default 1)",
    )
    p.add_argument("--seed", type=int, help="config seed (overrides the file's)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run of the same experiment name and storage path from its last checkpoints, with the settings it was started with",
    )
    p.add_argument(
        "--num-cpus",
        type=int,
        help="CPUs for a local Ray instance (ignored when RAY_ADDRESS points at a cluster)",
    )
    p.add_argument(
        "--verbose",
        type=int,
        default=0,
        choices=[0, 1, 2],
        help="Tune's own console output (default 0: only this command's progress lines)",
    )
    p.set_defaults(func=cmd_train)


def _add_evaluate(sub):
    p = sub.add_parser(
        "evaluate",
        help="run episodes with a saved DEPO / IPPO / PPO checkpoint",
        description=(
            "Load a checkpoint in this process (no cluster), run episodes deterministically, print "
            "mean and std of the return, and optionally write a video of one episode. MuJoCo renders "
            "offscreen: set MUJOCO_GL=egl (NVIDIA/Mesa EGL) or MUJOCO_GL=osmesa (software) on a "
            "machine without a display."
        ),
    )
    p.add_argument(
        "checkpoint", help="checkpoint folder (algo.save_to_path() or Tune's checkpoint_NNNNNN)"
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes to run (default 10)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--aggregation",
        help="DEPO/IPPO: act as average (Eq. 6), median, elite or voting (Table 3), or `all` for every "
        "member and aggregation; default: the checkpoint's configured aggregation",
    )
    g.add_argument("--member", type=int, help="DEPO/IPPO: act as member K alone")
    p.add_argument(
        "--explore", action="store_true", help="sample actions instead of acting deterministically"
    )
    p.add_argument("--seed", type=int, help="env seed (default: the checkpoint config's)")
    p.add_argument(
        "--video", help="write one episode to this .gif (or .mp4 with imageio-ffmpeg installed)"
    )
    p.set_defaults(func=cmd_evaluate)


def _add_plot(sub):
    p = sub.add_parser(
        "plot",
        help="learning curves from Tune result folders",
        description=(
            "Draw return vs env steps (ensemble vs members vs baselines, Fig. 4), mean diversity "
            "(Figs. 5, 7) and objective similarity cos(g_t, g_d) (Fig. 5) from Tune result folders; "
            "trials of one folder that differ only in seed are one curve with a shaded spread."
        ),
    )
    p.add_argument(
        "result_dirs",
        nargs="+",
        metavar="RESULT_DIR",
        help="Tune experiment folders (or trial folders)",
    )
    p.add_argument(
        "-o",
        "--output",
        default="learning_curves.png",
        help="PNG to write (default learning_curves.png)",
    )
    p.add_argument("--title", help="figure title")
    p.set_defaults(func=cmd_plot)


def _add_export(sub):
    p = sub.add_parser(
        "export",
        help="write a checkpoint's deployed policy as an ONNX or TorchScript file",
        description=(
            "Write a deterministic observation -> action model of a DEPO / IPPO / PPO checkpoint "
            "(observation filter, policy, action unsquashing) that runs without Ray: ONNX "
            '(-o policy.onnx; needs `pip install "rllib-depo[export]"`) or TorchScript (-o policy.pt).'
        ),
    )
    p.add_argument(
        "checkpoint", help="checkpoint folder (algo.save_to_path() or Tune's checkpoint_NNNNNN)"
    )
    p.add_argument(
        "-o", "--output", required=True, help="file to write: .onnx, or .pt / .ts for TorchScript"
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--aggregation", help="DEPO/IPPO: average (Eq. 6, default), median, elite or voting"
    )
    g.add_argument("--member", type=int, help="DEPO/IPPO: member K alone")
    p.set_defaults(func=cmd_export)


def _add_keys(sub):
    p = sub.add_parser("keys", help="list the config keys a tuned example may use for a trainable")
    p.add_argument("run", help="trainable name, e.g. DEPO, IPPO, PPO")
    p.set_defaults(func=cmd_keys)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Train, evaluate and plot DEPO (and PPO / IPPO baselines) with Ray RLlib.",
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="{train,evaluate,plot,export,keys}"
    )
    _add_train(sub)
    _add_evaluate(sub)
    _add_plot(sub)
    _add_export(sub)
    _add_keys(sub)
    return parser


# ---- commands -----------------------------------------------------------------


def _init_ray(num_cpus: Optional[int]):
    import ray

    address = os.environ.get("RAY_ADDRESS")
    if address:
        print(f"Connecting to the Ray cluster at {address}", flush=True)
        ray.init(address=address, log_to_driver=False)
    else:
        # address="local": a new local instance even if another one runs on this machine.
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)


def cmd_train(args) -> int:
    from rllib_depo.tools.runner import (
        check_not_started,
        experiment_dir,
        run_experiment,
        summarize,
        unfinished,
    )
    from rllib_depo.tools.tuned_examples import load_experiments, parse_json_option, prepare

    if args.checkpoint_freq < 0:
        raise UserInputError(f"--checkpoint-freq {args.checkpoint_freq} must be >= 0.")
    if args.resume and (args.stop or args.config or args.seed is not None or args.num_samples != 1):
        print(
            f"{PROG} train: warning: --resume continues each run with the settings it was started "
            "with; --stop, --config, --seed and --num-samples apply to experiments that start now.",
            file=sys.stderr,
        )
    specs = load_experiments(args.path)
    config_overrides = parse_json_option(args.config, "--config")
    stop_overrides = parse_json_option(args.stop, "--stop")
    # Check every experiment of the file before the first one starts.
    experiments = [
        prepare(
            name,
            spec,
            args.path,
            config_overrides=config_overrides,
            stop_overrides=stop_overrides,
            seed=args.seed,
            num_samples=args.num_samples,
        )
        for name, spec in specs.items()
    ]
    if not args.resume:
        for exp in experiments:
            check_not_started(exp, args.storage_path)
    if os.environ.get("RAY_ADDRESS") and "://" not in (args.storage_path or ""):
        print(
            f"{PROG} train: warning: on a multi-node cluster Tune needs a storage path every node "
            "can reach (a shared folder or a URI such as s3://bucket/results); give it with --storage-path.",
            file=sys.stderr,
        )
    from rllib_depo.tools.runner import local_resources, resource_message, trial_resources

    needs = {exp.name: trial_resources(exp) for exp in experiments}
    if not os.environ.get("RAY_ADDRESS"):
        # A local Ray instance: what it will offer is known before it starts.
        have = local_resources(args.num_cpus)
        for exp in experiments:
            problem = needs[exp.name] and resource_message(
                exp, needs[exp.name], have, "this machine's Ray instance"
            )
            if problem and not args.resume:
                raise UserInputError(problem)
    import ray

    _init_ray(args.num_cpus)
    if os.environ.get("RAY_ADDRESS"):
        # A cluster may add nodes (autoscaler): warn, do not refuse.
        have = {k: float(v) for k, v in ray.cluster_resources().items() if k in ("CPU", "GPU")}
        for exp in experiments:
            problem = needs[exp.name] and resource_message(
                exp, needs[exp.name], have, "the cluster (now)"
            )
            if problem:
                print(
                    f"{PROG} train: warning: {problem} Ignore this if an autoscaler adds nodes.",
                    file=sys.stderr,
                )
    status = EXIT_OK
    try:
        for exp in experiments:
            grid = run_experiment(
                exp,
                storage_path=args.storage_path,
                checkpoint_freq=args.checkpoint_freq,
                resume=args.resume,
                verbose=args.verbose,
            )
            for line in summarize(grid):
                print(line, flush=True)
            if grid.errors:
                status = EXIT_FAILED
            stopped = unfinished(grid, exp.stop)
            if stopped:
                # Tune handles Ctrl-C itself and returns: do not start the next experiment.
                print(
                    f"{PROG} train: {exp.name} was interrupted ({len(stopped)} trial(s) unfinished); "
                    f"run the same command with --resume to continue it from {experiment_dir(exp, args.storage_path)}.",
                    file=sys.stderr,
                )
                return EXIT_INTERRUPTED
    finally:
        ray.shutdown()
    return status


def cmd_evaluate(args) -> int:
    from rllib_depo.names import AGGREGATIONS, EVAL_AGGREGATIONS
    from rllib_depo.tools.evaluation import CheckpointPolicy, check_video_path

    if args.episodes < 1:
        raise UserInputError(f"--episodes {args.episodes} must be >= 1.")
    if args.aggregation not in (None, "all") + AGGREGATIONS:
        raise UserInputError(
            f"--aggregation {args.aggregation!r} is unknown: use one of {', '.join(AGGREGATIONS + ('all',))}."
        )
    if args.video:
        check_video_path(args.video)
        if not os.environ.get("DISPLAY"):
            # MuJoCo's default (GLFW) needs a display; EGL renders offscreen.
            os.environ.setdefault("MUJOCO_GL", "egl")
    policy = CheckpointPolicy(args.checkpoint, seed=args.seed)
    try:
        print(
            f"{policy.algo_cls.__name__} checkpoint {policy.path} on {policy._config.env}",
            flush=True,
        )
        member_runs = []
        if args.aggregation in ("elite", "median", "all") and policy.is_depo:
            chosen = policy.chosen_members()
            if min(chosen.values()) < 0:
                member_runs = policy.select_members(args.episodes, explore=args.explore)
                chosen = policy.chosen_members()
                print(
                    f"no member ranking recorded in the checkpoint; scored the members: elite {chosen['elite']}, median {chosen['median']}"
                )
            else:
                print(
                    f"members recorded in the checkpoint: elite {chosen['elite']}, median {chosen['median']}"
                )
        if args.aggregation == "all":
            if not policy.is_depo:
                raise UserInputError("--aggregation all applies to DEPO / IPPO ensembles.")
            runs = member_runs or [
                policy.run(args.episodes, member=k, explore=args.explore)
                for k in range(policy.num_policies)
            ]
            runs += [
                policy.run(args.episodes, aggregation=a, explore=args.explore) for a in AGGREGATIONS
            ]
        else:
            runs = [policy.run(args.episodes, args.aggregation, args.member, args.explore)]
        names = dict(zip(AGGREGATIONS, EVAL_AGGREGATIONS))
        for r in runs:
            label = names.get(r.policy, r.policy)
            print(
                f"{label:>10}: return {r.mean:.2f} +- {r.std:.2f} over {len(r.returns)} episodes (mean length {sum(r.lengths) / len(r.lengths):.0f})"
            )
    finally:
        policy.close()
    if args.video:
        # A second env runner whose env renders (rendering slows every step down).
        recorder = CheckpointPolicy(args.checkpoint, seed=args.seed, render=True)
        try:
            chosen = policy.chosen_members() if policy.is_depo else {}
            if chosen and min(chosen.values()) >= 0:
                recorder.module.set_selected_members(**chosen)
            agg = None if args.aggregation == "all" else args.aggregation
            rec = recorder.record(args.video, agg, args.member, args.explore)
        finally:
            recorder.close()
        print(f"video of one episode (return {rec.mean:.2f}) written to {args.video}")
    return EXIT_OK


def cmd_plot(args) -> int:
    from rllib_depo.tools.plotting import plot_results

    out = plot_results(args.result_dirs, args.output, title=args.title)
    print(f"learning curves written to {out}")
    return EXIT_OK


def cmd_export(args) -> int:
    from rllib_depo.tools.export import export

    name = export(args.checkpoint, args.output, aggregation=args.aggregation, member=args.member)
    print(f"{name} of {args.checkpoint} written to {args.output} (input 'obs', output 'action')")
    return EXIT_OK


def cmd_keys(args) -> int:
    from ray.rllib.algorithms.algorithm import Algorithm

    from rllib_depo.config_keys import valid_config_keys
    from rllib_depo.tools.tuned_examples import resolve_trainable

    cls = resolve_trainable(args.run)
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise UserInputError(f"{args.run} is not an RLlib algorithm; its config keys are its own.")
    defaults = cls.get_default_config().to_dict()
    for key in valid_config_keys(type(cls.get_default_config())):
        # Listed once, under the config dict's names (e.g. `lambda`; `lambda_` works too).
        if key in defaults or "_" + key in defaults:
            print(f"{key}: {defaults.get(key, defaults.get('_' + key))!r}")
    return EXIT_OK


# The library names its parameters; the command line names its flags.
_FLAG_TERMS = (
    ("num_episodes=", "--episodes "),
    ("member=", "--member "),
    ("aggregation=", "--aggregation "),
    ("an aggregation or a member applies", "--aggregation and --member apply"),
    ("video path ", "--video "),
    ("an .mp4 video needs", "--video *.mp4 needs"),
    ("recording a video: ", "--video: "),
)


def in_flag_terms(message: str) -> str:
    """A library message about a parameter, in terms of this command's flags."""
    for param, flag in _FLAG_TERMS:
        message = message.replace(param, flag)
    return message


def main(argv: Optional[List[str]] = None, prog: str = "rllib-depo") -> int:
    global PROG
    PROG = prog
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserInputError as e:
        print(f"{PROG} {args.command}: error: {in_flag_terms(str(e))}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(
            f"{PROG} {args.command}: interrupted; `{PROG} train ... --resume` continues a training run.",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED


def rllib_main() -> int:
    """The ``rllib`` console script: RLlib's removed ``rllib train file x.yaml`` command
    (Ray 2.61 ships no ``rllib`` script), the same commands and options as ``rllib-depo``."""
    return main(prog="rllib")


if __name__ == "__main__":
    sys.exit(main())
