"""Rounds 29 and 31 of the study: other test-time aggregations of the same final members.

Round 29 asks whether robust reductions of the members' actions fall less than Eq. 6;
round 31 (``--round 31``, below) whether choosing a member by its critic does.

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

Round 31 scores Table 3's Voting (the module's ``"voting"`` mode: at each state the
member whose critic gives the highest v_k(s) acts) the same way, on three sets:
``default`` (round 29's trials, critics on the shared batch), ``own`` (``depo-paper`` and
``ippo``, critic k on member k's rows, Eq. 2) and ``differ``. Beside d and g it records,
per Voting episode, how often the acting member changes, each member's share of steps,
and the critics' disagreement at the visited states (`voting_diagnostics`).

    python benchmarks/aggregations.py --round 31 --run --set own --storage ... [--shard 0/2]
    python benchmarks/aggregations.py --round 31 --report [--set own]

``--run`` writes ``benchmarks/study/{phase}/aggregations_30/{name}.json`` (round 29) or
``voting_30/{name}.json`` (round 31) per trial (to commit) and skips trials that have
one: it resumes after any stop. ``--report`` reads only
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
# Round 31's `own` set: trials whose critic k learns from member k's rows
# (``critic_on_shared_batch=False``, Eq. 2) and that have a committed 30-episode rescore.
OWN = {"confirmation": ("depo-paper", "ippo"), "long": ("depo-paper",)}
SETS = {"default": TRIALS, "own": OWN}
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


REDUCTIONS = {"action_median": action_median, "nearest_member": nearest_member}
VOTING = "voting"
# Per round: the folder of its results, its candidates, the sets it scores.
ROUNDS = {
    29: {"folder": "aggregations", "candidates": tuple(REDUCTIONS), "sets": ("default", "differ")},
    31: {"folder": "voting", "candidates": (VOTING,), "sets": ("default", "own", "differ")},
}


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


def _forward_before_5ded141(self, x: torch.Tensor) -> torch.Tensor:
    """``EnsembleLinear.forward`` as it was until commit 5ded141 (2026-12-18 04:46): a
    shared ``(B, in)`` input through ``matmul`` plus the bias, not ``baddbmm``. The same
    function, rounded differently: the rescores committed before that commit repeat
    only under it (round 31)."""
    if x.dim() == 2:
        return torch.matmul(x, self.weight) + self.bias
    return torch.baddbmm(self.bias, x, self.weight)


# The layer forwards a committed rescore may have run under, today's first: each trial is
# scored under the first whose Eq. 6 episodes repeat the committed ones.
FORWARDS = {"baddbmm": None, "matmul+bias (before 5ded141)": _forward_before_5ded141}


@contextlib.contextmanager
def computed_by(forward):
    """``EnsembleLinear.forward`` replaced by ``forward`` in this process (``None``: as it
    is), then restored."""
    from rllib_depo.torch.ensemble_mlp import EnsembleLinear

    before = EnsembleLinear.forward
    if forward is not None:
        EnsembleLinear.forward = forward
    try:
        yield
    finally:
        EnsembleLinear.forward = before


@contextlib.contextmanager
def votes_recorded(policy, calls: list):
    """While Voting acts, each forward pass's ``(member chosen, v_k(s) of all K critics)``
    appended to ``calls`` (one pair per action computed, in order)."""
    from rllib_depo.names import MEMBER_INDEX_COLUMN

    module = policy.module
    act = module._act

    def recording(obs, mode, explore=False):
        out = act(obs, mode, explore)
        if mode == VOTING:
            values = module.critic_values(obs.float())[:, 0]
            calls.append((int(out[MEMBER_INDEX_COLUMN][0]), [float(v) for v in values]))
        return out

    module._act = recording  # the instance attribute shadows the class's method
    try:
        yield
    finally:
        del module._act


def per_episode(calls: list, lengths: list) -> list:
    """``calls`` split into episodes of ``lengths`` steps. After each episode but the last
    the env runner computes one more action, on the episode's final observation, that the
    env discards while it resets (gymnasium's next-step autoreset): it is dropped."""
    if len(calls) != sum(lengths) + len(lengths) - 1:
        raise SystemExit(
            f"{len(calls)} recorded actions for episodes of {sum(lengths)} steps: the "
            "recording does not line up with the episodes."
        )
    out, i = [], 0
    for n in lengths:
        out.append(calls[i : i + n])
        i += n + 1
    return out


def voting_diagnostics(episodes: list, num_policies: int) -> dict:
    """Round 31's beside-the-decision numbers from the Voting episodes' recorded calls:
    the share of steps on which the acting member changed from the step before (within
    an episode), each member's share of all steps, and the critics' disagreement at the
    visited states: the mean of max_k v_k(s) - mean_k v_k(s) and the std over those
    states of mean_k v_k(s)."""
    chosen = [np.array([k for k, _ in ep]) for ep in episodes]
    values = np.array([v for ep in episodes for _, v in ep])  # (steps, K)
    switches = sum(int((c[1:] != c[:-1]).sum()) for c in chosen)
    pairs = sum(len(c) - 1 for c in chosen)
    allk = np.concatenate(chosen)
    return {
        "switch_rate": switches / max(pairs, 1),
        "member_share": (np.bincount(allk, minlength=num_policies) / len(allk)).tolist(),
        "critic_gap": float((values.max(1) - values.mean(1)).mean()),
        "value_std": float(values.mean(1).std()),
    }


def _out_path(phase: str, name: str, rnd: int = 29) -> str:
    folder = f"{ROUNDS[rnd]['folder']}_{EPISODES}"
    return os.path.join(learning.SNAPSHOT, phase, folder, name + ".json")


def jobs(which: str = "default"):
    """(phase, experiment name, its committed rescored row) of every trial of set
    ``which`` that has a committed 30-episode rescore: ``"default"`` (``TRIALS``),
    ``"own"`` (``OWN``) or ``"differ"`` (``DIFFER``, all in the confirmation phase)."""
    chosen_sets = SETS[which].items() if which in SETS else [("confirmation", None)]
    for phase, presets in chosen_sets:
        for _, variant, _, name in learning.jobs(phase):
            path = learning._rescored_path(phase, name, EPISODES)
            chosen = variant in presets if presets else name in DIFFER
            if chosen and os.path.exists(path):
                with open(path) as f:
                    (row,) = json.load(f)["rows"]
                yield phase, name, row


def score(args, phase: str, name: str, row: dict, strict: bool = True, rnd: int = 29) -> dict:
    """One trial's Eq. 6 ensemble and every candidate of round ``rnd``, 30 deterministic
    episodes each from the committed rescore's start states. The ensemble must repeat the
    committed episodes (``strict``, the decision's trials), else this stops; not ``strict``
    (the exploratory set) a mismatch is recorded (``ensemble_repeats``: False) and the
    candidates stay paired with this run's own ensemble episodes."""
    from rllib_depo.names import AVERAGE
    from rllib_depo.tools.evaluation import CheckpointPolicy

    trial = learning._scored_trials(
        argparse.Namespace(storage=args.storage, phase=phase), name, [row]
    )[0]
    policy = CheckpointPolicy(os.path.join(trial, row["checkpoint"]), seed=10_000)
    try:
        recorded = row["episode_returns"][ENSEMBLE]
        tried = {}
        for forward, fn in FORWARDS.items():
            with computed_by(fn):
                tried[forward] = policy.run(EPISODES, aggregation=AVERAGE)
            again = [round(x, 3) for x in tried[forward].returns]
            if again == recorded:
                break
        else:  # none repeats: today's forward, paired with its own Eq. 6 episodes
            forward, fn = next(iter(FORWARDS.items()))
            again = [round(x, 3) for x in tried[forward].returns]
            if strict:
                raise SystemExit(
                    f"{name}: the Eq. 6 ensemble's episodes {again[:3]}... do not repeat the "
                    f"committed rescore's {recorded[:3]}... under any of {list(FORWARDS)} "
                    f"(rescored on {row.get('cpu')}, here {learning.CPU_MODEL}): the "
                    "candidates would not be paired with it."
                )
        runs = {ENSEMBLE: tried[forward]}
        extra = {}
        for cand in ROUNDS[rnd]["candidates"]:
            if cand == VOTING:
                calls = []
                with computed_by(fn), votes_recorded(policy, calls):
                    runs[cand] = policy.run(EPISODES, aggregation=VOTING)
                extra[VOTING] = voting_diagnostics(
                    per_episode(calls, runs[cand].lengths), policy.num_policies
                )
            else:
                with computed_by(fn), reduced_by(REDUCTIONS[cand]):
                    runs[cand] = policy.run(EPISODES, aggregation=AVERAGE)
    finally:
        policy.close()
    keep = ("phase", "env", "algo", "preset", "seed", "env_steps", "checkpoint")
    return (
        {k: row[k] for k in keep}
        | {
            "episode_returns": {k: [round(x, 3) for x in r.returns] for k, r in runs.items()},
            "episode_lengths": {k: r.lengths for k, r in runs.items()},
            "ensemble_repeats": again == recorded,
            "forward": forward,
            "cpu": learning.CPU_MODEL,
        }
        | ({"diagnostics": extra} if extra else {})
    )


def run(args) -> None:
    shard, shards = (int(x) for x in args.shard.split("/"))
    for i, (phase, name, row) in enumerate(jobs(args.set)):
        out = _out_path(phase, name, args.round)
        if i % shards != shard or os.path.exists(out):
            continue
        start = time.time()
        result = score(args, phase, name, row, strict=args.set != "differ", rnd=args.round)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with open(out + ".part", "w") as f:
            json.dump(result, f, separators=(",", ":"))
        os.replace(out + ".part", out)
        print(f"{name} ({phase}): scored in {time.time() - start:.0f} s", flush=True)


def _falls(lengths) -> float:
    return float(np.mean([n < TIME_LIMIT for n in lengths]))


def _spearman(x, y) -> float:
    """Spearman's rank correlation of two equal-length sequences (average ranks for ties;
    NaN where either is constant)."""
    from scipy.stats import spearmanr

    if len(set(x)) < 2 or len(set(y)) < 2:
        return float("nan")
    return float(spearmanr(x, y).statistic)


TITLES = {
    29: "Round 29: robust aggregations",
    31: "Round 31: Voting (the member whose critic gives the highest v_k(s) acts)",
}


def report(which: str = "default", rnd: int = 29) -> str:
    """Per trial and pooled (1M, 3M; each env; DEPO and IPPO apart): every candidate of
    round ``rnd`` minus Eq. 6 (paired per episode, trial means), minus the held-out best
    member (g), and fall rates; for Voting also its diagnostics (`voting_diagnostics`) and
    the rank correlation of each member's share of steps with its committed mean return."""
    candidates = ROUNDS[rnd]["candidates"]
    rows = []
    for phase, name, rescored in jobs(which):
        path = _out_path(phase, name, rnd)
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
            "algo": rescored["algo"],
            "trial": f"{rescored['preset']} seed {rescored['seed']} ({phase})"
            + ("" if scored.get("ensemble_repeats", True) else " [not repeated: g unpaired]"),
            "members_falls": float(np.mean([_falls(ln[k]) for k in members])),
            "members_mean": float(np.mean([np.mean(ep[k]) for k in members])),
            # Not a policy: per start state, the member that did best there in hindsight,
            # minus the held-out best member: the most a choice of one member per
            # episode could add (a choice per step can add more).
            "hindsight_g": float((np.max([ep[k] for k in members], axis=0) - best).mean()),
        }
        for pol in (ENSEMBLE, *candidates):
            x = np.array(scored["episode_returns"][pol])
            r[pol] = float(x.mean())
            r[pol + "_falls"] = _falls(scored["episode_lengths"][pol])
            r[pol + "_g"] = float((x - best).mean())
            # Paired with this run's Eq. 6 episodes (the committed ones wherever they
            # repeat, which the decision's trials must).
            r[pol + "_d"] = float((x - np.array(scored["episode_returns"][ENSEMBLE])).mean())
        diag = scored.get("diagnostics", {}).get(VOTING)
        if diag:
            share = diag["member_share"]
            r |= {
                "switch_rate": diag["switch_rate"],
                "top_share": max(share),
                "rho": _spearman(share, [float(np.mean(ep[k])) for k in members]),
                "gap_ratio": diag["critic_gap"] / diag["value_std"],
            }
        rows.append(r)
    diag_cols = rnd == 31
    out = [
        f"{TITLES[rnd]} on the final checkpoints of set `{which}`, {EPISODES} deterministic "
        "episodes each, paired by start state with the committed rescore. g = policy minus "
        "the held-out best member; d = candidate minus Eq. 6 ensemble."
        + (
            " Hindsight: per start state the member best there, minus the held-out best "
            "member (not a policy: the most a choice of one member per episode could add)."
            " Voting's diagnostics: switch = share of steps whose acting member differs "
            "from the step before; top = the most-chosen member's share of steps; rho = "
            "Spearman, over members, of share of steps and committed mean return; gap = "
            "mean (max_k v_k - mean_k v_k) / std over states of mean_k v_k."
            if diag_cols
            else ""
        ),
        "",
        "| budget | env | trial | members' mean (falls) | ensemble (falls) | g | "
        + " | ".join(f"{c} (falls) | g | d" for c in candidates)
        + (" | switch | top | rho | gap" if diag_cols else "")
        + " |",
        "|" + "---|" * (6 + 3 * len(candidates) + 4 * diag_cols),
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
        for c in candidates:
            cells += [
                f"{r[c]:.0f} ({r[c + '_falls']:.2f})",
                f"{r[c + '_g']:+.0f}",
                f"{r[c + '_d']:+.0f}",
            ]
        if diag_cols:
            cells += [f"{r[k]:.3f}" for k in ("switch_rate", "top_share", "rho", "gap_ratio")]
        out.append("| " + " | ".join(cells) + " |")
    out += ["", "Pooled (mean +- SE over trials):", ""]
    groups = [(a, b, None) for a in ("DEPO", "IPPO") for b in ("1M", "3M", None)]
    groups += [
        (a, b, e) for a in ("DEPO", "IPPO") for b in ("1M", "3M") for e in ("Hopper", "Walker2d")
    ]
    for algo, budget, env in groups:
        sel = [
            r
            for r in rows
            if r["algo"] == algo and budget in (None, r["budget"]) and env in (None, r["env"])
        ]
        if not sel or (budget is None and len({r["budget"] for r in sel}) < 2):
            continue

        def ms(key):
            vals = [r[key] for r in sel if not np.isnan(r[key])]
            m, s = learning._mean_se(vals)
            if key.endswith(("_g", "_d")):
                return f"{m:+.0f} +- {s:.0f}"
            return f"{m:.3f} +- {s:.3f}" + (f" (n={len(vals)})" if len(vals) < len(sel) else "")

        label = f"{algo} {budget or '1M+3M'} {env or 'both envs'} ({len(sel)} trials)"
        parts = [f"ensemble g {ms(ENSEMBLE + '_g')}"]
        if diag_cols:
            parts.append(f"hindsight best member per episode (not a policy) g {ms('hindsight_g')}")
        parts += [f"falls: members' mean {ms('members_falls')}, ensemble {ms(ENSEMBLE + '_falls')}"]
        for c in candidates:
            parts.append(f"{c}: d {ms(c + '_d')}, g {ms(c + '_g')}, falls {ms(c + '_falls')}")
        if diag_cols and all("switch_rate" in r for r in sel):
            parts.append(
                "switch "
                + ms("switch_rate")
                + ", top "
                + ms("top_share")
                + ", rho "
                + ms("rho")
                + ", gap "
                + ms("gap_ratio")
            )
        out.append(f"- {label}: " + "; ".join(parts))
    return "\n".join(out)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="store_true", help="score the trials that have no file yet")
    p.add_argument("--report", action="store_true", help="print the tables from the files")
    p.add_argument("--storage", default=os.path.expanduser("~/ray_results/depo_study"))
    p.add_argument("--round", type=int, choices=sorted(ROUNDS), default=29, help="which round")
    p.add_argument(
        "--set",
        choices=("default", "own", "differ"),
        default="default",
        help="which trials (see TRIALS, OWN, DIFFER)",
    )
    p.add_argument("--shard", default="0/1", help="i/n: score every n-th trial from the i-th")
    args = p.parse_args()
    if args.set not in ROUNDS[args.round]["sets"]:
        p.error(
            f"--set {args.set} is not one of round {args.round}'s: {ROUNDS[args.round]['sets']}"
        )
    if args.run:
        torch.set_num_threads(1)  # as the final scores and rescores ran (learning.py)
        run(args)
    if args.report or not args.run:
        print(report(args.set, args.round))


if __name__ == "__main__":
    main()
