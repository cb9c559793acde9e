"""Round 30 of the study: what a floor under the KL coefficients changes under annealing.

Round 28 annealed ``DEPOConfig()``'s lr to 0 over 3M env steps
(``depo-default-clipnet-lranneal3m``); its members' adapted KL coefficients were halved
toward 0 over the last iterations. Round 30 runs the same variant with
``kl_coeff_min=0.05`` (``depo-default-clipnet-lranneal3m-klmin``). A DEPO trial repeats
exactly on the same CPU model, so each round-30 trial is round 28's same-seed trial
until the floor first binds, and the two are paired in training as well as in their
final episodes (the rescore's start states are the same for every trial of an env).

Per trial this prints, from committed files only (``benchmarks/study/long/``):

- where the two trials' curves first differ (training return or ``member_spread``, at the
  snapshot's 5-decimal rounding) and where a member's coefficient first sits on the floor;
- the coefficients and ``member_spread`` over the last 100 iterations (round 28's own
  coefficients were not kept in its snapshots: its note gives member 0's);
- the 30-episode final scores: ensemble, members, g (ensemble minus the held-out best
  member, ``learning.held_out_best``) and d (this ensemble minus round 28's, episode by
  episode), each mean +- one standard error over the 30 episodes.

    python benchmarks/kl_floor.py
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import learning  # noqa: E402  (the study's snapshots and statistics)

FLOORED = "depo-default-clipnet-lranneal3m-klmin"
REFERENCE = "depo-default-clipnet-lranneal3m"
FLOOR = learning.VARIANTS[FLOORED][1]["kl_coeff_min"]
LAST = 100  # iterations at the end that the round reads
EPISODES = 30


def _load(*parts):
    path = os.path.join(learning.SNAPSHOT, "long", *parts)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def _curve(name):
    snap = _load(name + ".json")
    return None if snap is None else next(iter(snap["curves"].values()))


def _episodes(name):
    snap = _load(f"rescored_{EPISODES}", name + ".json")
    return None if snap is None else snap["rows"][0]["episode_returns"]


def _close(a, b):
    if a is None or b is None:
        return a is b
    return abs(a - b) <= 1e-3 * max(abs(a), abs(b), 1e-3)


def first_difference(new: dict, ref: dict):
    """The first iteration (0-based) whose training return or member_spread differs."""
    for i, (a, b) in enumerate(zip(new["train_return"], ref["train_return"])):
        if not (_close(a, b) and _close(new["member_spread"][i], ref["member_spread"][i])):
            return i
    return None


def first_on_floor(new: dict):
    """The first iteration where some member's coefficient sits on the floor."""
    coeffs = list(new.get("kl_coeff", {}).values())
    for i in range(len(new["steps"])):
        if any(c[i] is not None and abs(c[i] - FLOOR) <= 1e-6 for c in coeffs):
            return i
    return None


def _fmt(xs):
    m, se = learning._mean_se(xs)
    return f"{m:.0f} +- {se:.0f}"


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else float("nan")


def trial_lines(env: str, seed: int) -> list:
    new_name = learning.experiment_name(env, FLOORED, seed)
    ref_name = learning.experiment_name(env, REFERENCE, seed)
    new, ref = _curve(new_name), _curve(ref_name)
    if new is None or ref is None:
        return []
    out = [f"## {env}-v5 seed {seed}: {new_name} against {ref_name}"]
    n = len(new["steps"])
    i = first_difference(new, ref)
    f = first_on_floor(new)
    out.append(
        f"- iterations {n} (round 28's {len(ref['steps'])}); curves first differ at "
        + ("none" if i is None else f"iteration {i} ({new['steps'][i] / 1e6:.2f}M steps)")
        + "; first on the floor at "
        + ("none" if f is None else f"iteration {f} ({new['steps'][f] / 1e6:.2f}M steps)")
    )
    coeffs = new.get("kl_coeff", {})
    if coeffs:
        c0 = coeffs["member_0"]
        on_floor = sum(
            any(c[j] is not None and abs(c[j] - FLOOR) <= 1e-6 for c in coeffs.values())
            for j in range(n - LAST, n)
        )
        out.append(
            f"- member 0's coefficient {c0[n - LAST - 1]:.3g} {LAST} iterations before the end, "
            f"mean {_mean(c0[n - LAST :]):.3g} over the last {LAST}, end {c0[-1]:.3g}; "
            f"iterations of the last {LAST} with a member on the floor: {on_floor}; "
            f"member 0's KL term, mean over the last {LAST}: "
            f"{_mean(new['kl']['member_0'][n - LAST :]):.3g}"
        )
    m = len(ref["steps"])
    out.append(
        f"- member_spread {LAST} iterations before the end / mean over the last {LAST}: "
        f"{new['member_spread'][n - LAST - 1]:.4f} / {_mean(new['member_spread'][n - LAST :]):.4f} "
        f"(round 28: {ref['member_spread'][m - LAST - 1]:.4f} / "
        f"{_mean(ref['member_spread'][m - LAST :]):.4f})"
    )
    ep_new, ep_ref = _episodes(new_name), _episodes(ref_name)
    if ep_new and ep_ref:
        for label, ep in (("this", ep_new), ("round 28", ep_ref)):
            members = learning.member_keys(ep)
            best = learning.held_out_best(ep, members)
            g = [x - y for x, y in zip(ep["ensemble"], best)]
            means = " / ".join(f"{_mean(ep[k]):.0f}" for k in members)
            mean_member = _mean([_mean(ep[k]) for k in members])
            out.append(
                f"- {label}: ensemble {_fmt(ep['ensemble'])}, members {means} "
                f"(mean {mean_member:.0f}), g {_fmt(g)}"
            )
        d = [x - y for x, y in zip(ep_new["ensemble"], ep_ref["ensemble"])]
        out.append(f"- d = ensemble minus round 28's, paired by episode: {_fmt(d)}")
    return out


def main() -> None:
    spec = learning.PHASES["long"]
    lines = []
    for seed in spec["seeds"]:
        for env in spec["envs"]:
            trial = trial_lines(env, seed)
            lines += trial + [""] if trial else []
    print("\n".join(lines) if lines else "no round-30 trial has a committed snapshot yet")


if __name__ == "__main__":
    main()
