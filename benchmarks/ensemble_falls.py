"""What the Eq. 6 ensemble does, episode by episode (target (2) of the study's issue).

Reads only the committed 30-episode rescores (``benchmarks/study/*/rescored_30/*.json``,
written by ``learning.py --rescore 30``); runs nothing. MuJoCo locomotion returns are
bimodal: an episode either runs to the 1000-step time limit or ends early when the
agent falls, and a fall costs most of the return. So each policy's score is mostly its
fall rate. Per DEPO trial this prints:

- the fall rate of the Eq. 6 ensemble against its members' mean fall rate, and the mean
  return of episodes that reach the time limit, ensemble against members' mean;
- whether the members' fall rates differ beyond binomial noise: the chi-square statistic
  of homogeneity of the K members' fall counts, with a Monte-Carlo p-value (a parametric
  bootstrap: counts drawn binomially at the pooled rate, so small expected counts need no
  asymptotic approximation), per trial and summed over trials;
- whether policies fall on the same episodes: episodes are paired across a trial's
  policies (``learning.py``'s ``final_scores`` reseeds the env at each policy's run, so
  episode i of every policy starts from the same state); summed over trials, the
  episodes on which two members both fall, and the ensemble and a member both fall,
  against the count expected if the two policies' falls were unrelated (each policy's
  falls are a function of the start state: evaluation is deterministic).

    python benchmarks/ensemble_falls.py                        # every DEPO preset
    python benchmarks/ensemble_falls.py depo-default-clipnet   # DEPOConfig() only
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import learning  # noqa: E402  (the study's committed rescores and its statistics)

TIME_LIMIT = 1000  # Hopper-v5's and Walker2d-v5's max_episode_steps
DRAWS = 20_000


def mean(x):
    return learning._mean_se(x)[0] if x else float("nan")


def se(x):
    return learning._mean_se(x)[1] if x else float("nan")


def chi_square(falls, n):
    """Homogeneity statistic of fall counts ``falls`` out of ``n`` episodes each (arrays
    over members; rows of draws allowed), at the pooled rate."""
    p = falls.sum(-1, keepdims=True) / n.sum()
    expected_f, expected_s = p * n, (1 - p) * n
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = (falls - expected_f) ** 2 / expected_f + (falls - expected_f) ** 2 / expected_s
    return np.nan_to_num(terms).sum(-1)


def trials(presets):
    """Every DEPO row of every phase's committed 30-episode rescore."""
    for phase in learning.PHASES:
        for row in learning.load_rescored(phase).get(30, []):
            if row["algo"] == "DEPO" and (not presets or row["preset"] in presets):
                yield phase, f"{row['env']} {row['preset']} seed {row['seed']}", row


def main(presets):
    rng = np.random.default_rng(0)
    by_env, chi_total, chi_null, n_tested, n_low = {}, 0.0, 0.0, 0, 0
    together = {"member-member": [0, 0.0], "ensemble-member": [0, 0.0]}  # [seen, expected]
    for phase, name, row in trials(presets):
        lengths, returns = row[learning.LENGTHS], row[learning.EPISODES]
        members = learning.member_keys(lengths)
        fell = {k: [n < TIME_LIMIT for n in lengths[k]] for k in lengths}
        full = {
            k: mean([r for r, n in zip(returns[k], lengths[k]) if n >= TIME_LIMIT]) for k in lengths
        }
        ens_fall, mem_fall = mean(fell["ensemble"]), mean([mean(fell[k]) for k in members])
        mem_full = [full[k] for k in members if full[k] == full[k]]
        d_full = full["ensemble"] - mean(mem_full) if mem_full else float("nan")
        falls = np.array([sum(fell[k]) for k in members], dtype=float)
        n = np.array([len(fell[k]) for k in members], dtype=float)
        p_value = float("nan")
        if 0 < falls.sum() < n.sum():
            stat = chi_square(falls, n)
            null = chi_square(
                rng.binomial(n.astype(int), falls.sum() / n.sum(), (DRAWS, len(n))), n
            )
            p_value = float((null >= stat - 1e-12).mean())
            chi_total += stat
            chi_null = chi_null + null
            n_tested += 1
            n_low += p_value < 0.05
        n_ep = len(fell["ensemble"])
        pairs = [("member-member", a, b) for i, a in enumerate(members) for b in members[i + 1 :]]
        pairs += [("ensemble-member", "ensemble", a) for a in members]
        for kind, a, b in pairs:
            together[kind][0] += sum(x and y for x, y in zip(fell[a], fell[b]))
            together[kind][1] += sum(fell[a]) * sum(fell[b]) / n_ep
        e = by_env.setdefault(row["env"], {"fall": [], "full": []})
        e["fall"].append(ens_fall - mem_fall)
        if d_full == d_full:
            e["full"].append(d_full)
        print(
            f"{phase:12s} {name:48s} falls: ensemble {ens_fall:.2f}, members "
            f"{' '.join(f'{mean(fell[k]):.2f}' for k in members)} (p {p_value:.3f}) | "
            f"full-length return: ensemble {full['ensemble']:.0f}, members' mean {mean(mem_full):.0f}"
        )
    print()
    for env, e in sorted(by_env.items()):
        print(
            f"{env}: {len(e['fall'])} trials; ensemble fall rate - members' mean "
            f"{mean(e['fall']):+.3f} +- {se(e['fall']):.3f} (SE); full-length return, ensemble - "
            f"members' mean {mean(e['full']):+.1f} +- {se(e['full']):.1f} ({len(e['full'])} trials)"
        )
    for kind, (seen, expected) in together.items():
        print(
            f"{kind} pairs: episodes on which both fall {seen}, expected if their falls were "
            f"unrelated {expected:.1f} ({seen / expected:.3f}x)"
        )
    if n_tested:
        p_sum = float((chi_null >= chi_total - 1e-9).mean())
        print(
            f"members' fall rates alike? {n_tested} trials with falls: summed chi-square "
            f"{chi_total:.1f} (Monte-Carlo p {p_sum:.4f}, {DRAWS} draws); {n_low} trials with "
            f"p < 0.05 (at most {0.05 * n_tested:.1f} expected if every trial's members were alike)"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
