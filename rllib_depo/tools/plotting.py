"""Learning curves of DEPO / IPPO / PPO runs from Ray Tune result folders.

``plot_results`` draws one PNG with three panels, after the paper's figures:

1. Return vs environment steps (Fig. 4): per run the ensemble evaluation return
   (the Eq. 6 uniform mixture, "DEPO avg." in Fig. 4), the best member's and the
   mean of the members' training returns; for a PPO run its training return (and
   its evaluation return when it was evaluated).
2. Mean diversity reward vs environment steps (Fig. 5 / Fig. 7, "average
   diversity" E sum_i r_d^(i) / K).
3. Objective similarity cos<g_t, g_d> between the task and diversity gradients
   vs environment steps (Fig. 5).

Each curve is the mean over the seeds of a run on a common env-step grid (linear
interpolation, inside the env-step range that all seeds cover); the shaded band
is the min..max over seeds. Trials of one experiment folder whose configs differ
only in ``seed`` form one run.

``load_runs`` reads ``result.json`` (one JSON dict per line, as Tune writes it)
and ``params.json`` of every trial folder below the given folders. Mistakes in
what the user gives raise ``UserInputError``. Ray itself is not needed here.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from rllib_depo.names import (
    DIVERSITY_REWARD_MEAN,
    ENSEMBLE_EVAL,
    EPISODE_RETURN_MEAN,
    MEMBER_RETURN_KEY,
    OBJECTIVE_SIMILARITY,
    member_key,
)
from rllib_depo.tools.errors import UserInputError

# Tune / RLlib result keys (new API stack).
STEPS = "num_env_steps_sampled_lifetime"
ENV_RUNNERS = "env_runners"
EVALUATION = "evaluation"
LEARNERS = "learners"
MODULE_ID = "default_policy"  # ray.rllib.core.DEFAULT_MODULE_ID
RESULT_FILE = "result.json"
PARAMS_FILE = "params.json"

# Series names in ``Trial.series`` / ``Run.curve``.
EVAL_ENSEMBLE = "eval_ensemble"  # evaluation["ensemble"]: Eq. 6 average, "DEPO avg."
EVAL_RETURN = "eval_return"  # evaluation["env_runners"]: a plain PPO run's evaluation
TRAIN_RETURN = "train_return"  # env_runners.episode_return_mean (all training episodes)
TRAIN_MEMBER_MEAN = "train_member_mean"  # mean over k of member_k's training return
TRAIN_MEMBER_BEST = "train_member_best"  # max over k of member_k's training return
EVAL_MEMBER_MEAN = "eval_member_mean"  # mean over k of evaluation["member_k"] (where evaluated)
EVAL_MEMBER_BEST = "eval_member_best"  # max over k of evaluation["member_k"]
DIVERSITY = "diversity"  # learners.default_policy.diversity_reward_mean (Fig. 5, 7)
SIMILARITY = "objective_similarity"  # learners.default_policy.objective_similarity

BAND = "min..max over seeds"
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")  # "<function f at 0x7f..>" differs per process


@dataclass
class Trial:
    """One Tune trial: env steps per reported iteration and the series read from it."""

    path: str
    seed: object
    steps: np.ndarray
    series: Dict[str, np.ndarray]  # name -> values aligned with ``steps``, NaN where missing
    params: dict = field(default_factory=dict, repr=False)


@dataclass
class Curve:
    """A series of a run averaged over seeds on a common env-step grid."""

    x: np.ndarray
    mean: np.ndarray
    low: np.ndarray  # min over seeds
    high: np.ndarray  # max over seeds
    num_seeds: int


@dataclass
class Run:
    """Trials of one experiment folder that differ only in ``seed``."""

    label: str
    algorithm: str  # Tune trainable name: "DEPO", "IPPO", "PPO", ...
    experiment: str  # experiment folder
    trials: List[Trial]

    @property
    def seeds(self) -> list:
        return [t.seed for t in self.trials]

    def has(self, name: str) -> bool:
        return any(np.isfinite(t.series.get(name, np.array([]))).any() for t in self.trials)

    def curve(self, name: str) -> Optional[Curve]:
        """Mean and min..max over the seeds that report ``name``, or None if none does."""
        per_seed = []
        for t in self.trials:
            y = t.series.get(name)
            if y is None:
                continue
            ok = np.isfinite(y)
            if ok.any():
                per_seed.append((t.steps[ok], y[ok]))
        if not per_seed:
            return None
        lo = max(x[0] for x, _ in per_seed)
        hi = min(x[-1] for x, _ in per_seed)
        if lo > hi:  # seeds do not overlap in env steps: nothing common to average
            return None
        grid = np.unique(np.concatenate([x for x, _ in per_seed]))
        grid = grid[(grid >= lo) & (grid <= hi)]
        ys = np.stack([np.interp(grid, x, y) for x, y in per_seed])
        return Curve(grid, ys.mean(0), ys.min(0), ys.max(0), len(per_seed))


# ----------------------------------------------------------------------------- loading


def load_runs(result_dirs: Union[str, os.PathLike, Sequence[Union[str, os.PathLike]]]) -> List[Run]:
    """Runs found below ``result_dirs`` (experiment folders, trial folders, or folders
    holding several experiments), in path order."""
    if isinstance(result_dirs, (str, os.PathLike)):
        result_dirs = [result_dirs]
    result_dirs = list(result_dirs)
    if not result_dirs:
        raise UserInputError(
            "No result folder given. Pass one or more Tune experiment or trial folders."
        )
    trial_dirs: List[str] = []
    for d in result_dirs:
        for t in _find_trial_dirs(os.fspath(d)):
            if t not in trial_dirs:  # an experiment folder and one of its trials
                trial_dirs.append(t)

    groups: Dict[tuple, List[Trial]] = {}
    meta: Dict[tuple, Tuple[str, str, dict]] = {}
    names = {}
    for t in sorted(trial_dirs):
        trial, algo = _load_trial(t, names)
        exp_dir = os.path.dirname(t)
        config = _comparable(trial.params)
        key = (exp_dir, algo, json.dumps(config, sort_keys=True, default=str))
        groups.setdefault(key, []).append(trial)
        meta[key] = (algo, exp_dir, config)

    runs = []
    for key, trials in groups.items():
        algo, exp_dir, config = meta[key]
        # Name what tells runs of one experiment and algorithm apart (e.g. a grid search).
        siblings = [meta[k][2] for k in groups if k[:2] == key[:2]]
        differing = sorted(k for k in config if any(s.get(k) != config[k] for s in siblings))
        label = f"{algo}: {os.path.basename(exp_dir)}"
        if differing:
            label += " (" + ", ".join(f"{k}={config[k]}" for k in differing[:3]) + ")"
        trials.sort(key=lambda tr: str(tr.seed))
        runs.append(Run(label, algo, exp_dir, trials))
    return runs


def _find_trial_dirs(d: str) -> List[str]:
    if not os.path.isdir(d):
        what = "is a file" if os.path.exists(d) else "does not exist"
        raise UserInputError(
            f"Result folder {d!r} {what}. Pass a Tune experiment folder (STORAGE/EXPERIMENT) "
            "or one of its trial folders (the ones holding result.json)."
        )
    if os.path.isfile(os.path.join(d, RESULT_FILE)):
        return [os.path.realpath(d)]
    found = [os.path.realpath(root) for root, _, files in os.walk(d) if RESULT_FILE in files]
    if not found:
        raise UserInputError(
            f"Result folder {d!r} has no {RESULT_FILE} anywhere below it, so it holds no Tune "
            "trial results. Pass the experiment folder that Tune wrote (its storage_path/name), "
            "or a trial folder inside it."
        )
    return sorted(found)


def _load_trial(trial_dir: str, names: dict) -> Tuple[Trial, str]:
    path = os.path.join(trial_dir, RESULT_FILE)
    results = _read_results(path)
    params = _read_params(os.path.join(trial_dir, PARAMS_FILE)) or results[-1].get("config") or {}
    algo = _algorithm(trial_dir, results[-1].get("trial_id"), params, names)
    return trial_from_results(trial_dir, path, results, params, algo), algo


def trial_from_results(trial_dir: str, path: str, results, params: dict, algo: str) -> Trial:
    """The ``Trial`` of ``results`` (RLlib result dicts, one per iteration) of an ``algo``
    run with ``params``; ``path`` names where they came from in error messages."""
    rows = [(float(r[STEPS]), r) for r in results if _finite(r.get(STEPS))]
    if not rows:
        raise UserInputError(
            f"{path!r} has no {STEPS!r} in any of its {len(results)} results, so there is no "
            "env-step axis to plot against. Plot results of RLlib's new API stack (DEPO, IPPO, PPO)."
        )
    by_step = {}
    for s, r in rows:  # sorted by env steps; a restored trial's repeated step keeps the last
        by_step[s] = r
    steps = np.array(sorted(by_step))
    rows = [by_step[s] for s in steps]

    members = sorted(
        {
            int(m.group(1))
            for r in rows
            for k in r.get(ENV_RUNNERS) or {}
            if (m := MEMBER_RETURN_KEY.match(k))
        }
    )
    # Evaluation values only from the iterations that evaluated (RLlib repeats the
    # last evaluation's values in the next iteration's result).
    ev_rows = [r if evaluated(r) else {} for r in rows]
    series = {
        TRAIN_RETURN: [_get(r, ENV_RUNNERS, EPISODE_RETURN_MEAN) for r in rows],
        EVAL_ENSEMBLE: [_get(r, EVALUATION, ENSEMBLE_EVAL, EPISODE_RETURN_MEAN) for r in ev_rows],
        EVAL_RETURN: [_get(r, EVALUATION, ENV_RUNNERS, EPISODE_RETURN_MEAN) for r in ev_rows],
        DIVERSITY: [_get(r, LEARNERS, MODULE_ID, DIVERSITY_REWARD_MEAN) for r in rows],
        SIMILARITY: [_get(r, LEARNERS, MODULE_ID, OBJECTIVE_SIMILARITY) for r in rows],
    }
    if algo == "IPPO" or params.get("use_diversity") is False:
        # IPPO and the no-diversity ablation compute neither (no r_d, no g_d). Their
        # learners no longer log them, but results written before that hold zeros:
        # not a measurement, so not a curve. (A Tune run's params.json holds the
        # settings given, so IPPO's own default use_diversity=False is not in it.)
        del series[DIVERSITY], series[SIMILARITY]
    if members:
        per_member = np.array(
            [
                [_get(r, ENV_RUNNERS, member_key(k, EPISODE_RETURN_MEAN)) for k in members]
                for r in rows
            ]
        )
        for k, col in zip(members, per_member.T):
            series[member_key(k, "train_return")] = col
            series[member_key(k, "eval_return")] = [
                _get(r, EVALUATION, f"member_{k}", EPISODE_RETURN_MEAN) for r in ev_rows
            ]
        # Mean and best (max) over the members that report on an iteration.
        series[TRAIN_MEMBER_MEAN] = _row_reduce(per_member, np.mean)
        series[TRAIN_MEMBER_BEST] = _row_reduce(per_member, np.max)
        evaluated_members = np.array(
            [series[member_key(k, "eval_return")] for k in members], dtype=float
        ).T
        if np.isfinite(evaluated_members).any():
            # The members' own evaluation returns: the same quantity as the ensemble's.
            series[EVAL_MEMBER_MEAN] = _row_reduce(evaluated_members, np.mean)
            series[EVAL_MEMBER_BEST] = _row_reduce(evaluated_members, np.max)
    series = {k: np.asarray(v, dtype=float) for k, v in series.items()}
    return Trial(trial_dir, params.get("seed"), steps, series, params)


def evaluated(result: dict) -> bool:
    """Whether evaluation ran in this (Tune) result's iteration: every
    ``evaluation_interval``-th iteration. RLlib repeats the previous evaluation's
    values under ``result["evaluation"]`` in the next iteration, so the presence of
    the key does not tell."""
    interval = (result.get("config") or {}).get("evaluation_interval")
    if not interval or EVALUATION not in result:
        return False
    return int(result.get("training_iteration", 0)) % int(interval) == 0


def _row_reduce(a: np.ndarray, fn) -> np.ndarray:
    """``fn`` over the finite values of each row; NaN for a row without any."""
    return np.array([fn(row[np.isfinite(row)]) if np.isfinite(row).any() else np.nan for row in a])


def _read_results(path: str) -> List[dict]:
    try:
        with open(path) as f:
            lines = [line for line in f.read().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise UserInputError(
            f"Cannot read {path!r}: {e}. Check that the file is readable."
        ) from None
    results = []
    for i, line in enumerate(lines):
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines) - 1 and results:
                break  # the trial is still writing its last line
            raise UserInputError(
                f"{path!r} line {i + 1} is not JSON ({e}); Tune writes one JSON dict per line. "
                "Pass the folders of Tune's result files unchanged."
            ) from None
        if not isinstance(r, dict):
            raise UserInputError(
                f"{path!r} line {i + 1} is not a JSON dict; Tune writes one dict per line."
            )
        results.append(r)
    if not results:
        raise UserInputError(
            f"{path!r} is empty: that trial has not reported an iteration yet. Wait until it has, "
            "or pass only the folders of trials that have results."
        )
    return results


def _read_params(path: str) -> dict:
    try:
        with open(path) as f:
            params = json.load(f)
    except (OSError, ValueError):
        return {}
    return params if isinstance(params, dict) else {}


def _algorithm(trial_dir: str, trial_id, params: dict, names: dict) -> str:
    """The Tune trainable name: from the experiment state, else the trial folder name
    (Tune names it TRAINABLE_ENV_ID_...), else guessed from the config."""
    exp_dir = os.path.dirname(trial_dir)
    if exp_dir not in names:
        names[exp_dir] = _trainable_names(exp_dir)
    if trial_id in names[exp_dir]:
        return names[exp_dir][trial_id]
    prefix = os.path.basename(trial_dir).split("_", 1)[0]
    if prefix.isidentifier() and prefix.upper() == prefix:  # "DEPO", "IPPO", "PPO", "APPO"
        return prefix
    if "num_policies" in params:
        independent = not params.get("use_diversity", True) and not params.get(
            "use_data_sharing", True
        )
        return "IPPO" if independent else "DEPO"
    return "PPO" if "clip_param" in params else "unknown"


def _trainable_names(exp_dir: str) -> Dict[str, str]:
    """trial_id -> trainable_name from Tune's experiment_state-*.json files."""
    out = {}
    try:
        files = sorted(
            f for f in os.listdir(exp_dir) if re.fullmatch(r"experiment_state.*\.json", f)
        )
    except OSError:
        return out
    for fname in files:
        try:
            with open(os.path.join(exp_dir, fname)) as f:
                for entry in json.load(f).get("trial_data", []):
                    info = json.loads(entry[0] if isinstance(entry, list) else entry)
                    out[info["trial_id"]] = info["trainable_name"]
        except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError):
            continue
    return out


def _comparable(params: dict) -> dict:
    """The config without ``seed``, flattened, with per-process object addresses removed."""
    flat = {}

    def walk(prefix, v):
        if isinstance(v, dict) and v:
            for k, w in v.items():
                walk(f"{prefix}{k}/", w)
        else:
            flat[prefix.rstrip("/")] = _ADDRESS.sub("", v) if isinstance(v, str) else v

    for k, v in params.items():
        if k != "seed":
            walk(f"{k}/", v)
    return flat


def _get(d, *keys) -> float:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return math.nan
        d = d[k]
    return float(d) if _finite(d) else math.nan


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# ----------------------------------------------------------------------------- plotting

# Panel 1 line styles (one colour per run): Fig. 4's "DEPO avg." and the members.
_RETURN_STYLES = [
    (EVAL_ENSEMBLE, "-", 2.0, "ensemble eval (Eq. 6 average, 'DEPO avg.')"),
    (EVAL_RETURN, "-", 2.0, "evaluation return (PPO)"),
    (EVAL_MEMBER_BEST, "--", 1.3, "best member, evaluation"),
    (EVAL_MEMBER_MEAN, ":", 1.5, "mean of members, evaluation"),
    (TRAIN_MEMBER_BEST, "--", 1.3, "best member, training"),
    (TRAIN_MEMBER_MEAN, ":", 1.5, "mean of members, training"),
    (TRAIN_RETURN, "-.", 1.3, "training return (PPO; DEPO / IPPO: all training episodes)"),
]


def _return_series(run: Run) -> List[str]:
    """Panel 1's curves of a run: the ensemble against its members evaluated the same way
    where the members were evaluated, else against their (stochastic) training returns."""
    members = (
        (EVAL_MEMBER_BEST, EVAL_MEMBER_MEAN)
        if run.has(EVAL_MEMBER_BEST)
        else (TRAIN_MEMBER_BEST, TRAIN_MEMBER_MEAN)
    )
    names = [n for n in (EVAL_ENSEMBLE,) + members if run.has(n)]
    if not names:  # a plain PPO run (or one without per-member returns)
        names = [n for n in (EVAL_RETURN, TRAIN_RETURN) if run.has(n)]
    return names


def _check_output(output) -> str:
    out = os.fspath(output)
    if not out.lower().endswith(".png"):
        raise UserInputError(
            f"Output {out!r} does not end in .png; the plot is a PNG image. Pass e.g. -o curves.png."
        )
    parent = os.path.dirname(os.path.abspath(out))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as e:
        raise UserInputError(
            f"Cannot create the folder of output {out!r}: {e}. Pick a writable place."
        ) from None
    if os.path.isdir(out) or not os.access(parent, os.W_OK):
        raise UserInputError(
            f"Cannot write output {out!r}: {parent!r} is not writable or the name is a folder. "
            "Pick a writable file path ending in .png."
        )
    return out


def plot_results(result_dirs, output, title: Optional[str] = None) -> str:
    """Draw the learning curves of the runs below ``result_dirs`` into the PNG ``output``
    and return its path."""
    return plot_runs(load_runs(result_dirs), output, title)


def plot_runs(runs: Sequence[Run], output, title: Optional[str] = None) -> str:
    """Draw the learning curves of ``runs`` into the PNG ``output`` and return its path."""
    out = _check_output(output)

    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, axes = plt.subplots(1, 3, figsize=(17, 5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    panels = [
        (axes[0], None, "episode return", "Return (Fig. 4)"),
        (axes[1], DIVERSITY, "mean diversity reward", "Average diversity (Fig. 5, 7)"),
        (axes[2], SIMILARITY, "cos(g_t, g_d)", "Objective similarity (Fig. 5)"),
    ]
    styles = {n: (ls, lw, text) for n, ls, lw, text in _RETURN_STYLES}
    run_handles, used_styles = [], []
    for i, run in enumerate(runs):
        c = colors[i % len(colors)]
        run_handles.append(
            Line2D([], [], color=c, lw=2, label=f"{run.label} [{len(run.trials)} seed(s)]")
        )
        for ax, name, _, _ in panels:
            for n in _return_series(run) if name is None else [name]:
                curve = run.curve(n)
                if curve is None:
                    continue
                ls, lw, _ = styles.get(n, ("-", 1.5, n))
                if name is None and n not in used_styles:
                    used_styles.append(n)
                ax.plot(
                    curve.x,
                    curve.mean,
                    ls,
                    color=c,
                    lw=lw,
                    marker="." if len(curve.x) < 20 else None,
                )
                if curve.num_seeds > 1:
                    ax.fill_between(curve.x, curve.low, curve.high, color=c, alpha=0.18, lw=0)

    for ax, name, ylabel, panel_title in panels:
        ax.set_title(panel_title)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if not ax.lines:
            key = {None: EPISODE_RETURN_MEAN, DIVERSITY: DIVERSITY_REWARD_MEAN}.get(
                name, OBJECTIVE_SIMILARITY
            )
            note = f"no run reports {key}" + ("\n(DEPO runs do)" if name else "")
            ax.text(0.5, 0.5, note, ha="center", va="center", transform=ax.transAxes, color="0.4")
    if used_styles:
        style_legend = axes[0].legend(
            [Line2D([], [], color="k", ls=styles[n][0], lw=styles[n][1]) for n in used_styles],
            [styles[n][2] for n in used_styles],
            loc="best",
            fontsize=8,
        )
        axes[0].add_artist(style_legend)
    ncol = max(1, min(len(run_handles), 3))
    fig.legend(handles=run_handles, loc="lower center", ncol=ncol, fontsize=9, frameon=False)
    fig.suptitle((title + "\n" if title else "") + f"mean over seeds; shaded: {BAND}", fontsize=11)
    fig.tight_layout(rect=(0, 0.06 + 0.04 * ((len(run_handles) - 1) // 3), 1, 1))
    try:
        fig.savefig(out, dpi=110)
    except OSError as e:
        raise UserInputError(f"Cannot write output {out!r}: {e}. Pick a writable path.") from None
    finally:
        plt.close(fig)
    return out
