"""Running tuned examples through Ray Tune: progress lines, storage, resume, summaries."""

import math
import os
from typing import Any, Dict, List, Optional

from ray.tune import Callback

from rllib_depo.tools.errors import UserInputError
from rllib_depo.tools.tuned_examples import Experiment


class ProgressPrinter(Callback):
    """A Tune callback printing one line per training iteration of every trial.

    A module-level class: Tune pickles the run's callbacks into the experiment
    state, and a restored run (``--resume``) then uses this code, not a copy.
    """

    def on_trial_result(self, iteration, trials, trial, result, **info):
        from rllib_depo.names import (
            DIVERSITY_REWARD_MEAN,
            ENSEMBLE_EVAL,
            EPISODE_RETURN_MEAN,
            MEMBER_RETURN_KEY,
        )
        from rllib_depo.tools.plotting import evaluated

        runners = result.get("env_runners", {}) or {}
        # Members with no finished episode this iteration report NaN; leave them
        # out (Python's max() of a list holding NaN depends on the order).
        members = [v for k, v in runners.items() if MEMBER_RETURN_KEY.match(k)]
        finite = [v for v in members if _finite(v)]
        ev = (result.get("evaluation", {}) or {}) if evaluated(result) else {}
        ensemble = (ev.get(ENSEMBLE_EVAL) or ev.get("env_runners") or {}).get(EPISODE_RETURN_MEAN)
        learner = (result.get("learners", {}) or {}).get("default_policy", {}) or {}
        parts = [
            f"{trial.trial_id} iter {result.get('training_iteration', 0):4d}",
            f"{result.get('time_total_s', 0.0):7.1f} s",
            f"env steps {result.get('num_env_steps_sampled_lifetime', 0):9.0f}",
            f"return {_fmt(runners.get(EPISODE_RETURN_MEAN))}",
        ]
        if members:
            parts.append(f"best member {_fmt(max(finite) if finite else None)}")
        if ensemble is not None:
            parts.append(f"eval {'ensemble' if ENSEMBLE_EVAL in ev else 'return'} {_fmt(ensemble)}")
        if DIVERSITY_REWARD_MEAN in learner:
            parts.append(f"diversity {learner[DIVERSITY_REWARD_MEAN]:.4g}")
        print("  ".join(parts), flush=True)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def _fmt(x) -> str:
    return f"{x:8.1f}" if _finite(x) else "     n/a"


def resolve_storage_path(storage_path: Optional[str]) -> str:
    """Tune's storage path: a URI (s3://, gs://, ...) as given, a local path absolute."""
    path = storage_path or "~/ray_results"
    return path if "://" in path else os.path.abspath(os.path.expanduser(path))


def experiment_dir(exp: Experiment, storage_path: Optional[str]) -> str:
    return resolve_storage_path(storage_path).rstrip("/") + "/" + exp.name


def check_not_started(exp: Experiment, storage_path: Optional[str]) -> None:
    """A new run must not write into a folder that holds another run of the same name."""
    from ray import tune

    exp_dir = experiment_dir(exp, storage_path)
    if tune.Tuner.can_restore(exp_dir):
        raise UserInputError(
            f"{exp_dir} already holds a run of experiment {exp.name!r}. Add --resume to continue it, "
            "or give another --storage-path (or move the folder) to start a new one; a second run "
            "in the same folder would be mixed up with the first (e.g. counted as another seed)."
        )


def unfinished(grid, stop: Dict[str, Any]) -> List[str]:
    """Trials that ended without an error and without meeting a stop criterion: Tune
    stopped them (Ctrl-C, a session's end), and ``--resume`` would continue them."""
    from ray.tune.utils import flatten_dict

    if not stop:
        return []
    out = []
    for result in grid:
        if result.error:
            continue
        flat = flatten_dict(result.metrics or {}, delimiter="/")
        if not any(isinstance(flat.get(k), (int, float)) and flat[k] >= v for k, v in stop.items()):
            out.append(os.path.basename(result.path))
    return out


def run_experiment(
    exp: Experiment,
    *,
    storage_path: Optional[str] = None,
    checkpoint_freq: int = 10,
    resume: bool = False,
    verbose: int = 0,
    num_to_keep: Optional[int] = None,
):
    """Run (or, with ``resume``, continue) one experiment with Tune; returns the ResultGrid.

    ``num_to_keep``: checkpoints kept per trial (the newest; default all)."""
    from ray import tune

    storage_path = resolve_storage_path(storage_path)
    exp_dir = experiment_dir(exp, storage_path)
    if resume and tune.Tuner.can_restore(exp_dir):
        print(f"Resuming {exp.name} from {exp_dir}", flush=True)
        tuner = tune.Tuner.restore(exp_dir, trainable=exp.run, resume_unfinished=True, resume_errored=True)
        return tuner.fit()
    param_space = dict(exp.config)
    param_space["env"] = exp.env
    tuner = tune.Tuner(
        exp.run,
        param_space=param_space,
        tune_config=tune.TuneConfig(num_samples=exp.num_samples),
        run_config=tune.RunConfig(
            name=exp.name,
            storage_path=storage_path,
            stop=exp.stop,
            verbose=verbose,
            callbacks=[ProgressPrinter()],
            checkpoint_config=tune.CheckpointConfig(
                checkpoint_frequency=checkpoint_freq, checkpoint_at_end=True, num_to_keep=num_to_keep
            ),
        ),
    )
    print(f"Running {exp.name} ({exp.run} on {exp.env}); results in {exp_dir}", flush=True)
    return tuner.fit()


def summarize(grid) -> List[str]:
    """One line per trial: its final iteration, return and checkpoint."""
    lines = []
    for result in grid:
        metrics = result.metrics or {}
        ckpt = result.checkpoint.path if result.checkpoint else "none"
        state = f"ERROR: {type(result.error).__name__}: {result.error}" if result.error else "ok"
        lines.append(
            f"{os.path.basename(result.path)}: {state}; iteration {metrics.get('training_iteration')}, "
            f"env steps {metrics.get('num_env_steps_sampled_lifetime')}, "
            f"return {metrics.get('env_runners', {}).get('episode_return_mean')}; checkpoint {ckpt}"
        )
    return lines
