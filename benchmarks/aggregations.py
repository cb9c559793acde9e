"""Round 29 of the study: do robust aggregations of the members' actions fall less than Eq. 6?

The episode analysis (``ensemble_falls.py``) found that Eq. 6's deterministic average of
the members' means falls at about its members' mean rate, so it cannot beat the best
member where members differ in fall rate. This benchmark scores, on the committed final
checkpoints of ``DEPOConfig()`` (``depo-default-clipnet``), two test-time aggregations
that keep Eq. 6's inputs (each member's executed mean, the same as the ensemble's) and
change only how the K actions are reduced to one:

- ``action_median``: the coordinate-wise median of the K members' actions. Up to
  (K - 1) / 2 members' outlying actions in a dimension cannot move it; Eq. 6's mean
  moves with every member. If the average falls because one member's outlying action
  drags it, the median falls less.
- ``nearest_member``: at each state the action of the member nearest (Euclidean) to the
  Eq. 6 average, i.e. the member with the least summed squared distance to the others
  (sum_j |a_k - a_j|^2 = K |a_k - abar|^2 + const). It is always an action some member
  would take; the average need not be. If the average falls because it blends members'
  actions into one none of them takes, this falls less.

Each checkpoint is scored like ``learning.py --rescore 30``: deterministic, one env copy,
``CheckpointPolicy(seed=10_000)``, so episode i of every policy starts from the same
state as the committed rescore's episode i (paired). The Eq. 6 ensemble is scored again
first, and its episodes must repeat the committed ones (same checkpoint, same start
states, same CPU model), else the trial stops with an error.

    python benchmarks/aggregations.py --run --storage /work/results/study [--shard 0/2]
    python benchmarks/aggregations.py --report
    python benchmarks/aggregations.py --run --set differ ...   # exploratory, see DIFFER

``--run`` writes ``benchmarks/study/{phase}/aggregations_30/{name}.json`` per trial (to
commit) and skips trials that have one: it resumes after any stop. ``--report`` reads only
those files and the committed rescores: per trial and pooled, each candidate against the
Eq. 6 ensemble (paired by episode) and against the held-out best member (g, as the
study's), and its fall rate against the ensemble's and the members' mean.
"""

import argparse
import contextlib
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import learning  # noqa: E402  (the study's trials, rescores and statistics)

EPISODES = 30
TIME_LIMIT = 1000  # Hopper-v5's and Walker2d-v5's max_episode_steps
# DEPOConfig()'s trials with a committed 30-episode rescore: 1M env steps (seeds 0-6) and
# 3M (seeds 0-2, constant and annealed lr). Round 29's decision reads these.
TRIALS = {
    "confirmation": ("depo-default-clipnet",),
    "more-seeds": ("depo-default-clipnet",),
    "long": ("depo-default-clipnet", "depo-default-clipnet-lranneal3m"),
}
# Exploratory (decides nothing; `--set differ`): the other presets' 1M trials whose members
# differ in fall rate (homogeneity p < 0.05 in `ensemble_falls.py`, chosen from the members'
# committed episodes before any candidate ran on them), where a reduction of the members'
# actions has something to choose between.
DIFFER = (
    "hopper-depo-default-clipnet-ensenv-seed0",
    "hopper-depo-default-clipnet-mask-seed1",
    "hopper-depo-default-klstep-kltsched-long-seed1",
    "hopper-depo-default-klstep-kltsched-seed0",
    "walker2d-depo-default-clipnet-ensenv-seed0",
    "walker2d-depo-default-clipnet-ensenv-seed2",
    "walker2d-depo-default-clipnet-kllast-seed0",
    "walker2d-depo-default-k3-seed1",
    "walker2d-depo-default-klstep-seed2",
    "walker2d-depo-seed0",
)
ENSEMBLE = "ensemble"


def action_median(actions: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Coordinate-wise median of the members' actions ``(K, B, A)`` -> ``(B, A)`` (for
    odd K the middle value; torch takes the lower middle for even K)."""
    return actions.median(dim=dim).values


def nearest_member(actions: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Per state, the member's action nearest to the members' average ``(K, B, A)`` ->
    ``(B, A)`` (ties: the lowest member index)."""
    assert dim == 0
    k = ((actions - actions.mean(dim=0)) ** 2).sum(-1).argmin(dim=0)
    return actions[k, torch.arange(actions.shape[1])]


CANDIDATES = {"action_median": action_median, "nearest_member": nearest_member}


@contextlib.contextmanager
def reduced_by(fn):
    """The module's Eq. 6 reduction (``objectives.ensemble_average``, which the RLModule
    calls for its "average" mode) replaced by ``fn`` in this process, then restored."""
    from rllib_depo import objectives

    before = objectives.ensemble_average
    objectives.ensemble_average = fn
    try:
        yield
    finally:
        objectives.ensemble_average = before


def _out_path(phase: str, name: str) -> str:
    return os.path.join(learning.SNAPSHOT, phase, f"aggregations_{EPISODES}", name + ".json")


def jobs(which: str = "default"):
    """(phase, experiment name, its committed rescored row) of every trial of set
    ``which`` that has a committed 30-episode rescore: ``"default"`` (``TRIALS``) or
    ``"differ"`` (``DIFFER``, all in the confirmation phase)."""
    for phase, presets in TRIALS.items() if which == "default" else [("confirmation", None)]:
        for _, variant, _, name in learning.jobs(phase):
            path = learning._rescored_path(phase, name, EPISODES)
            chosen = variant in presets if presets else name in DIFFER
            if chosen and os.path.exists(path):
                with open(path) as f:
                    (row,) = json.load(f)["rows"]
                yield phase, name, row


def score(args, phase: str, name: str, row: dict, strict: bool = True) -> dict:
    """One trial's Eq. 6 ensemble and every candidate, 30 deterministic episodes each
    from the committed rescore's start states. The ensemble must repeat the committed
    episodes (``strict``, the decision's trials), else this stops; not ``strict`` (the
    exploratory set) a mismatch is recorded (``ensemble_repeats``: False) and the
    candidates stay paired with this run's own ensemble episodes."""
    from rllib_depo.names import AVERAGE
    from rllib_depo.tools.evaluation import CheckpointPolicy

    trial = learning._scored_trials(
        argparse.Namespace(storage=args.storage, phase=phase), name, [row]
    )[0]
    policy = CheckpointPolicy(os.path.join(trial, row["checkpoint"]), seed=10_000)
    try:
        runs = {ENSEMBLE: policy.run(EPISODES, aggregation=AVERAGE)}
        recorded = row["episode_returns"][ENSEMBLE]
        again = [round(x, 3) for x in runs[ENSEMBLE].returns]
        if again != recorded and strict:
            raise SystemExit(
                f"{name}: the Eq. 6 ensemble's episodes {again[:3]}... do not repeat the "
                f"committed rescore's {recorded[:3]}... (rescored on {row.get('cpu')}, here "
                f"{learning.CPU_MODEL}): the candidates would not be paired with it."
            )
        for cand, fn in CANDIDATES.items():
            with reduced_by(fn):
                runs[cand] = policy.run(EPISODES, aggregation=AVERAGE)
    finally:
        policy.close()
    keep = ("phase", "env", "algo", "preset", "seed", "env_steps", "checkpoint")
    return {k: row[k] for k in keep} | {
        "episode_returns": {k: [round(x, 3) for x in r.returns] for k, r in runs.items()},
        "episode_lengths": {k: r.lengths for k, r in runs.items()},
        "ensemble_repeats": again == recorded,
        "cpu": learning.CPU_MODEL,
    }


def run(args) -> None:
    shard, shards = (int(x) for x in args.shard.split("/"))
    for i, (phase, name, row) in enumerate(jobs(args.set)):
        out = _out_path(phase, name)
        if i % shards != shard or os.path.exists(out):
            continue
        start = time.time()
        result = score(args, phase, name, row, strict=args.set == "default")
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with open(out + ".part", "w") as f:
            json.dump(result, f, separators=(",", ":"))
        os.replace(out + ".part", out)
        print(f"{name} ({phase}): scored in {time.time() - start:.0f} s", flush=True)


def _falls(lengths) -> float:
    return float(np.mean([n < TIME_LIMIT for n in lengths]))


def report(which: str = "default") -> str:
    """Per trial and pooled (1M, 3M; each env): every candidate minus Eq. 6 (paired per
    episode, trial means), minus the held-out best member (g), and fall rates."""
    rows = []
    for phase, name, rescored in jobs(which):
        path = _out_path(phase, name)
        if not os.path.exists(path):
            continue
        with open(path) as f:
            scored = json.load(f)
        ep, ln = dict(rescored["episode_returns"]), dict(rescored["episode_lengths"])
        members = learning.member_keys(ep)
        best = np.array(learning.held_out_best(ep, members))
        r = {
            "budget": "1M" if phase != "long" else "3M",
            "env": rescored["env"].split("-")[0],
            "trial": f"{rescored['preset']} seed {rescored['seed']} ({phase})"
            + ("" if scored.get("ensemble_repeats", True) else " [not repeated: g unpaired]"),
            "members_falls": float(np.mean([_falls(ln[k]) for k in members])),
            "members_mean": float(np.mean([np.mean(ep[k]) for k in members])),
        }
        for pol in (ENSEMBLE, *CANDIDATES):
            x = np.array(scored["episode_returns"][pol])
            r[pol] = float(x.mean())
            r[pol + "_falls"] = _falls(scored["episode_lengths"][pol])
            r[pol + "_g"] = float((x - best).mean())
            # Paired with this run's Eq. 6 episodes (the committed ones wherever they
            # repeat, which the decision's trials must).
            r[pol + "_d"] = float((x - np.array(scored["episode_returns"][ENSEMBLE])).mean())
        rows.append(r)
    out = [
        f"Round 29: robust aggregations on DEPOConfig()'s final checkpoints, {EPISODES} "
        "deterministic episodes each, paired by start state with the committed rescore. "
        "g = policy minus the held-out best member; d = candidate minus Eq. 6 ensemble.",
        "",
        "| budget | env | trial | members' mean (falls) | ensemble (falls) | g | "
        + " | ".join(f"{c} (falls) | g | d" for c in CANDIDATES)
        + " |",
        "|" + "---|" * (6 + 3 * len(CANDIDATES)),
    ]
    for r in rows:
        cells = [
            r["budget"],
            r["env"],
            r["trial"],
            f"{r['members_mean']:.0f} ({r['members_falls']:.2f})",
            f"{r[ENSEMBLE]:.0f} ({r[ENSEMBLE + '_falls']:.2f})",
            f"{r[ENSEMBLE + '_g']:+.0f}",
        ]
        for c in CANDIDATES:
            cells += [
                f"{r[c]:.0f} ({r[c + '_falls']:.2f})",
                f"{r[c + '_g']:+.0f}",
                f"{r[c + '_d']:+.0f}",
            ]
        out.append("| " + " | ".join(cells) + " |")
    out += ["", "Pooled (mean +- SE over trials):", ""]
    groups = [("1M", None), ("3M", None), ("1M", "Hopper"), ("1M", "Walker2d")]
    groups += [("3M", "Hopper"), ("3M", "Walker2d"), (None, None)]
    for budget, env in groups:
        sel = [r for r in rows if budget in (None, r["budget"]) and env in (None, r["env"])]
        if not sel:
            continue

        def ms(key):
            m, s = learning._mean_se([r[key] for r in sel])
            return f"{m:+.0f} +- {s:.0f}" if key.endswith(("_g", "_d")) else f"{m:.3f} +- {s:.3f}"

        label = f"{budget or '1M+3M'} {env or 'both envs'} ({len(sel)} trials)"
        parts = [f"ensemble g {ms(ENSEMBLE + '_g')}"]
        parts += [f"falls: members' mean {ms('members_falls')}, ensemble {ms(ENSEMBLE + '_falls')}"]
        for c in CANDIDATES:
            parts.append(f"{c}: d {ms(c + '_d')}, g {ms(c + '_g')}, falls {ms(c + '_falls')}")
        out.append(f"- {label}: " + "; ".join(parts))
    return "\n".join(out)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="store_true", help="score the trials that have no file yet")
    p.add_argument("--report", action="store_true", help="print the tables from the files")
    p.add_argument("--storage", default=os.path.expanduser("~/ray_results/depo_study"))
    p.add_argument(
        "--set", choices=("default", "differ"), default="default", help="which trials (see DIFFER)"
    )
    p.add_argument("--shard", default="0/1", help="i/n: score every n-th trial from the i-th")
    args = p.parse_args()
    if args.run:
        torch.set_num_threads(1)  # as the final scores and rescores ran (learning.py)
        run(args)
    if args.report or not args.run:
        print(report(args.set))


if __name__ == "__main__":
    main()
