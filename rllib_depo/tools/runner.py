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
            ensemble_key,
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
        # The Eq. 6 ensemble's training episodes (num_ensemble_envs > 0 only).
        acting = runners.get(ensemble_key(EPISODE_RETURN_MEAN))
        if acting is not None:
            parts.append(f"ensemble {_fmt(acting)}")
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
    param_space = dict(exp.config)
    param_space["env"] = exp.env
    if resume and tune.Tuner.can_restore(exp_dir):
        print(f"Resuming {exp.name} from {exp_dir}", flush=True)
        for line in check_resume_state(exp_dir):
            print(f"rllib-depo train: note: {line}", flush=True)
        try:
            # The param space is not in Tune's tuner.pkl: without it, a restart (an
            # unreadable experiment state) would run trials with the defaults.
            tuner = tune.Tuner.restore(
                exp_dir,
                trainable=exp.run,
                resume_unfinished=True,
                resume_errored=True,
                param_space=param_space,
            )
        except ValueError as e:
            raise UserInputError(
                f"--resume {exp.name}: {e}. Resume with the same file and --config/--seed/--num-samples "
                "the run was started with."
            ) from None
        return tuner.fit()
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
                checkpoint_frequency=checkpoint_freq,
                checkpoint_at_end=True,
                num_to_keep=num_to_keep,
            ),
        ),
    )
    print(f"Running {exp.name} ({exp.run} on {exp.env}); results in {exp_dir}", flush=True)
    return tuner.fit()


# ---- resources ----------------------------------------------------------------------


def trial_resources(exp: Experiment) -> Optional[Dict[str, float]]:
    """The CPUs and GPUs one trial of ``exp`` asks Ray for (RLlib's own request: the
    driver/local learner, env runners, evaluation env runners, remote learners), or None
    for trainables that are not RLlib algorithms."""
    from ray.rllib.algorithms.algorithm import Algorithm

    from rllib_depo.tools.tuned_examples import first_variant

    cls = exp.trainable
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        return None
    config = dict(first_variant(exp.config))
    config["env"] = exp.env
    need = cls.default_resource_request(config).required_resources
    return {"CPU": float(need.get("CPU", 0)), "GPU": float(need.get("GPU", 0))}


def resource_message(
    exp: Experiment, need: Dict[str, float], have: Dict[str, float], where: str
) -> Optional[str]:
    """Why one trial of ``exp`` cannot start on ``have`` (None when it can), and how to run it smaller."""
    short = [k for k in ("CPU", "GPU") if need.get(k, 0) > have.get(k, 0) + 1e-9]
    if not short:
        return None
    c = exp.config
    parts = [
        f"{c.get('num_env_runners', c.get('num_workers', 2))} env runner(s)",
        f"{c.get('evaluation_num_env_runners', 0)} evaluation env runner(s)",
        f"{c.get('num_learners', 0)} remote learner(s) (0: the learner runs in the trial's own process)",
    ]
    asked = ", ".join(f"{need[k]:g} {k}" for k in short)
    has = ", ".join(f"{have.get(k, 0):g} {k}" for k in short)
    return (
        f"{exp.name} needs {asked} per trial ({'; '.join(parts)}) but {where} has {has}: the trial would "
        'wait PENDING. Run it smaller, e.g. --config \'{"num_env_runners": 1, "evaluation_num_env_runners": 0}\' '
        "(the train batch stays the same; sampling takes longer), or give Ray more logical CPUs with "
        "--num-cpus (they are then shared by the processes)."
    )


def local_resources(num_cpus: Optional[int]) -> Dict[str, float]:
    """What a local Ray instance started with ``--num-cpus`` (or all cores) offers."""
    gpus = 0
    try:
        import torch

        gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    except ImportError:
        pass
    return {"CPU": float(num_cpus or os.cpu_count() or 1), "GPU": float(gpus)}


# ---- resuming -----------------------------------------------------------------------
# Tune writes its experiment state (experiment_state-*.json) every few seconds, in
# place: a run killed while it writes leaves it empty, and one killed between a
# checkpoint and the next state write leaves a state that does not know the newest
# checkpoint. Tune then silently restarts the experiment, or the trial, from iteration 1.


def _checkpoint_index(name: str) -> int:
    return (
        int(name.rsplit("_", 1)[1])
        if name.startswith("checkpoint_") and name.rsplit("_", 1)[1].isdigit()
        else -1
    )


def complete_checkpoints(trial_dir: str) -> List[str]:
    """The trial's checkpoint folders that RLlib finished writing, oldest first."""
    out = []
    for name in sorted(os.listdir(trial_dir)) if os.path.isdir(trial_dir) else []:
        path = os.path.join(trial_dir, name)
        if _checkpoint_index(name) >= 0 and all(
            os.path.exists(os.path.join(path, f))
            for f in ("rllib_checkpoint.json", "algorithm_state.pkl")
        ):
            out.append(name)
    return out


def _read_experiment_state(path: str):
    from ray.tune.utils.serialization import _loads_with_cloudpickle

    try:
        with open(path) as f:
            return _loads_with_cloudpickle(f.read())
    except Exception:  # empty or cut short
        return None


def check_resume_state(exp_dir: str) -> List[str]:
    """What ``--resume`` will do, in plain words, where Tune would otherwise be silent.

    An unreadable newest experiment state is moved aside (``.unreadable``) when an
    older readable one exists, so Tune restores from that instead of restarting.
    For every trial whose newest complete checkpoint on disk is newer than the one
    Tune's state knows, says which checkpoint the trial continues from (or that it
    restarts from iteration 1) and why; for every trial folder with checkpoints that
    Tune's state does not know at all (Tune syncs its state to storage in the
    background, so a kill can leave an older state that predates the trial), says that
    Tune starts it again in a new folder and how to continue from the kept checkpoint.
    """
    from ray.tune.experiment.trial import Trial

    notes = []
    states = sorted(
        f for f in os.listdir(exp_dir) if f.startswith("experiment_state-") and f.endswith(".json")
    )
    state = None
    while states:
        newest = os.path.join(exp_dir, states.pop())
        state = _read_experiment_state(newest)
        if state is not None:
            break
        if states:
            os.replace(newest, newest + ".unreadable")
            notes.append(
                f"Tune's newest experiment state {os.path.basename(newest)} is unreadable (the run was "
                f"killed while Tune wrote it); moved it aside and resuming from {states[-1]}."
            )
    trial_dirs = sorted(d for d in os.listdir(exp_dir) if os.path.isdir(os.path.join(exp_dir, d)))
    on_disk = {d: complete_checkpoints(os.path.join(exp_dir, d)) for d in trial_dirs}
    if state is None:
        saved = [f"{d}/{c[-1]}" for d, c in on_disk.items() if c]
        notes.append(
            "Tune's experiment state is unreadable (the run was killed while Tune wrote it), so Tune "
            "restarts every trial of this experiment from iteration 1 in new trial folders"
            + (
                f"; the checkpoints on disk ({', '.join(saved)}) are kept but not continued from."
                if saved
                else "."
            )
        )
        return notes
    known_dirs = set()
    for trial_json, _ in state.get("trial_data", []):
        try:
            trial = Trial.from_json_state(trial_json, stub=True)
        except Exception:
            continue
        name = trial.storage.trial_dir_name
        known_dirs.add(name)
        known = trial.storage.current_checkpoint_index
        newest = max((_checkpoint_index(c) for c in on_disk.get(name, [])), default=-1)
        if newest > known:
            start = (
                f"continues from checkpoint_{known:06d}"
                if known >= 0
                else "restarts from iteration 1"
            )
            notes.append(
                f"trial {trial.trial_id} {start}: Tune saved its state before checkpoint_{newest:06d} was "
                "registered (the run was killed right after writing it), and Tune restores only "
                "checkpoints its state knows."
            )
    for name, ckpts in on_disk.items():
        if ckpts and name not in known_dirs:
            notes.append(
                f"trial folder {name} (newest checkpoint {ckpts[-1]}) is not in Tune's experiment "
                "state (Tune's newest state on disk predates the trial: the run was killed before the "
                "next save reached the disk), so Tune does not continue it and starts the trial again "
                f"from iteration 1 in a new folder; {name} is kept. To continue from its checkpoint "
                f"outside Tune: Algorithm.from_checkpoint('{os.path.join(exp_dir, name, ckpts[-1])}')."
            )
    return notes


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
