"""Learning study: which of DEPO's small-budget remedies make the ensemble earn its keep.

A benchmark, not a test. Every run is a Tune experiment (one per env and variant,
the seeds its trials) below ``--storage``; the sweep resumes after any interruption:
finished experiments are kept, unfinished trials continue from their last checkpoint
(every ``--checkpoint-freq`` iterations), missing ones start. Each finished
experiment's final scores are written to ``{storage}/{phase}/{name}/final.json`` at
once, and ``--report`` turns all of them into ``docs/learning.json`` and the tables
of ``docs/learning.md`` (between its markers; the analysis around them is written by
hand), ``--plot`` into curves. ``--snapshot`` (run it, and commit, at every stop) copies
finished experiments' scores and curves into ``benchmarks/study/`` and archives the
stopped unfinished ones there (checkpoints and Tune's state, a few MB each; one a live
worker still trains is left for a snapshot after it stops): a later session,
even on a fresh checkout, skips the former and continues the latter. In the
confirmation it also keeps each finished trial's scored checkpoint
(``benchmarks/study/confirmation/final/``), so the trained policies can be scored again.

Phases (``PHASES``):

- ``screening``: Hopper-v5 and Walker2d-v5, 300k env steps, seeds 0-1: DEPO with the
  paper's mechanisms, each remedy alone, all remedies, all but one; PPO with and
  without its KL penalty and gradient clip (PPO's settings are chosen for PPO).
- ``confirmation``: Hopper-v5 and Walker2d-v5, 1M env steps, seeds 0-2: DEPO with
  the chosen defaults, DEPO with the paper's mechanisms, PPO, IPPO; one experiment
  per seed (``{env}-{variant}-seed{n}``), run seed by seed (see ``jobs``).
- ``more-seeds``: the confirmation's protocol on seeds 3-6 for ``DEPOConfig()``
  (that of rounds 9-12 on seeds 3-4; that of round 13 and PPO on 3-6; its K = 1,
  round 18, on 3-6; its ``kl_window="last"``, rounds 22 and 24, on 3-9); the report
  pools them with the confirmation's seeds 0-2.
- ``long``: ``DEPOConfig()`` and PPO at 3M env steps, seeds 0-2, Walker2d-v5 first
  (round 26): what two more million steps add to the confirmation's trials;
  ``depo-paper`` (round 27); both with lr annealed to 0 at 3M (round 28); the annealed
  default with a floor under its KL coefficients (round 30, a pilot).
- ``precision``: Hopper-v5, 300k env steps, seeds 0-2: DEPO's defaults with the
  learner in fp32 and under bf16 autocast (``learner_precision``). Needs a CPU with
  bf16 instructions (AVX512-BF16 / AMX): elsewhere DEPO refuses bf16 before training.

All variants share ``BASE``: the PPO paper's MuJoCo settings (Schulman et al.
2017, Table 3: 2048-step batches, here 2000 = 5 env copies x 400, Adam 3e-4,
10 epochs, minibatch 64, gamma 0.99, lambda 0.95, clip 0.2, 64x64 tanh networks)
with RLlib's adaptive KL penalty (0.2, target 0.01). Variants differ only in the
settings their entry names.

Two workers run at once (``--workers 2``, one trial each: a trial keeps about one
core busy, so 2 on 2 cores), each in its own process with its own Ray, taking the
next experiment nobody holds (a claim file per experiment, freed when its process
dies). Run the sweep from a separate copy of the tree (``git worktree add``) so
edits cannot reach running workers.

    python benchmarks/learning.py --phase screening --workers 2     # run / resume
    python benchmarks/learning.py --phase screening --status        # what is done
    python benchmarks/learning.py --phase screening --variants depo-obs-nodiv-sc-ppoclip
    python benchmarks/learning.py --report                          # docs/learning.*
    python benchmarks/learning.py --phase confirmation --rescore 30 --workers 2

Final scores: each trial's last checkpoint (at the budget), evaluated with
``rllib-depo evaluate``'s code in the worker: one env copy, deterministic,
``--final-episodes`` (10) episodes per policy (every member and aggregation for
DEPO / IPPO, the policy for PPO), config seed 10000 (episodes unseen in training; the
env's seed is 1,010,000: RLlib's EnvRunner adds 1e6 for an evaluation config).
``--rescore N`` scores the same checkpoints again with N episodes (ensemble and
members), for tighter ensemble-vs-member comparisons; its tables follow the others.
Its first 10 episodes repeat the recorded ones only on the CPU model that scored them
(rows keep ``cpu``; rounding differs between models and MuJoCo episodes diverge):
elsewhere it stops, or with ``--rescore-anywhere`` keeps a fresh draw, marked so.
"""

import argparse
import collections
import contextlib
import errno
import fcntl
import glob
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_STORAGE = os.path.join(ROOT, "benchmarks", "results", "study")
# Committed: each finished experiment's final scores and compact curves (`--snapshot`),
# so a later session reports and continues the sweep without the Tune folders.
SNAPSHOT = os.path.join(ROOT, "benchmarks", "study")
DOCS = os.path.join(ROOT, "docs")


def _code_version() -> str:
    """The commit the runs are made with (the tree's HEAD, '+' if it has changes)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.strip()
        return head + ("+" if dirty else "") if head else "unknown"
    except OSError:
        return "unknown"


CODE_VERSION = _code_version()


def _cpu_model() -> str:
    """The CPU the scores are computed on: floating-point results, and so MuJoCo's
    chaotic episodes, differ between CPU models, so a rescore repeats the recorded
    episodes only on the model that scored them."""
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return " ".join(line.split(":", 1)[1].split())
    return platform.processor() or platform.machine() or "unknown"


CPU_MODEL = _cpu_model()

# ---- what is run ----------------------------------------------------------------

# Shared by every variant: the PPO paper's MuJoCo settings (see the module docstring).
BASE = {
    "train_batch_size": 2000,
    "minibatch_size": 64,
    "num_epochs": 10,
    "lr": 3e-4,
    "gamma": 0.99,
    "lambda_": 0.95,
    "clip_param": 0.2,
    "vf_clip_param": float("inf"),
    "entropy_coeff": 0.0,
    "use_kl_loss": True,
    "kl_coeff": 0.2,
    "kl_target": 0.01,
    "grad_clip": 10.0,
}
MODEL = {"fcnet_hiddens": [64, 64], "fcnet_activation": "tanh"}
NUM_POLICIES = 5
CONFIRMATION_STEPS = 1_000_000  # the confirmation's budget (the issue: >= 1M env steps)

# DEPO's mechanisms as the paper has them (Eqs. 12-14, 19, 21, Table 7), written out
# so that the study does not depend on DEPOConfig's defaults.
PAPER = {
    "kl_reference": "behaviour",
    "kl_adaptation": "penalty",
    "kl_target_schedule": None,
    "bounded_diversity": False,
    "grad_clip_scope": "member",
    "tau": 0.005,
    "observation_filter": "NoFilter",
    "use_diversity": True,
    "critic_on_shared_batch": False,
}
REMEDIES = {
    "obsnorm": {"observation_filter": "MeanStdFilter"},
    "klown": {"kl_reference": "own"},
    "bounded": {"bounded_diversity": True},
    "clipnet": {"grad_clip_scope": "network"},
    "tau05": {"tau": 0.05},
}
ALL = {k: v for r in REMEDIES.values() for k, v in r.items()}
# PPO (and IPPO) observe through the same filter as the DEPO variants they face.
PPO_BASE = {"observation_filter": "MeanStdFilter"}
# Second round (after the first showed PPO far ahead and the combination of all
# remedies pulling members apart): the paper with observation normalisation, where
# each critic learns from the whole shared batch (5x the rows), with and without the
# diversity regularisation and bounded diversity.
OBS = {**PAPER, **REMEDIES["obsnorm"]}
SHARED_CRITIC = {"critic_on_shared_batch": True}


def _default_mechanisms():
    """DEPOConfig()'s own settings (those PPO does not have), and a check that the
    study's shared settings are DEPOConfig()'s (DEPOConfig() is depo-default-clipnet;
    "depo" is the default before round 7, depo-default-klstep the default of rounds 7-8
    and depo-default-klstep-kltsched that of rounds 9-12, see _variants)."""
    from rllib_depo.baselines import depo_own_settings
    from rllib_depo.depo import DEFAULT_MODEL, DEFAULT_OBSERVATION_FILTER, DEFAULT_TRAINING

    mismatched = {
        k: (v, DEFAULT_TRAINING.get(k)) for k, v in BASE.items() if DEFAULT_TRAINING.get(k) != v
    }
    assert not mismatched and MODEL == DEFAULT_MODEL, (
        f"the study's BASE is not DEPOConfig()'s: {mismatched}"
    )
    return {**depo_own_settings(DEFAULT_TRAINING), "observation_filter": DEFAULT_OBSERVATION_FILTER}


DEFAULT_MECHANISMS = _default_mechanisms()


def _variants():
    v = {"depo-paper": ("DEPO", dict(PAPER))}
    for name, remedy in REMEDIES.items():
        v[f"depo-{name}"] = ("DEPO", {**PAPER, **remedy})
    v["depo-all"] = ("DEPO", {**PAPER, **ALL})
    for name, remedy in REMEDIES.items():
        v[f"depo-all-no-{name}"] = (
            "DEPO",
            {**PAPER, **{k: x for k, x in ALL.items() if k not in remedy}},
        )
    # Which remedy carries depo-all-no-klown: it without one more (kl_reference stays
    # "behaviour" in all of these).
    no_klown = v["depo-all-no-klown"][1]
    for name, remedy in REMEDIES.items():
        if name != "klown":
            v[f"depo-all-no-klown-no-{name}"] = (
                "DEPO",
                {**no_klown, **{k: PAPER[k] for k in remedy}},
            )
    # Added 2026-12-18, after depo-all-no-klown's first 1M seed fell behind the default:
    # the same with every critic on the whole shared batch, the default's one mechanism
    # it lacks. So it is DEPOConfig()'s default with the diversity regularisation back
    # on (bounded, tau 0.05) and separate clips: can diversity join the default?
    v["depo-all-no-klown-sc"] = ("DEPO", {**no_klown, **SHARED_CRITIC})
    # Added 2026-12-18 (round 7): the same with the KL coefficient adapted on each
    # member's own step (kl_adaptation="own_step", see depo-default-klstep): does the
    # diversity regularisation spread the members further once the coefficient no
    # longer ratchets up?
    v["depo-all-no-klown-sc-klstep"] = (
        "DEPO",
        {**no_klown, **SHARED_CRITIC, "kl_adaptation": "own_step"},
    )
    v["depo-obs-nodiv"] = ("DEPO", {**OBS, "use_diversity": False})
    v["depo-obs-nodiv-sc"] = ("DEPO", {**OBS, "use_diversity": False, **SHARED_CRITIC})
    v["depo-obs-bounded-sc"] = ("DEPO", {**OBS, **REMEDIES["bounded"], **SHARED_CRITIC})
    v["depo-obs-bounded"] = ("DEPO", {**OBS, **REMEDIES["bounded"]})
    # K PPO learners on the shared batch: PPO's clip (Eq. 5) instead of TSC (Eq. 18).
    v["depo-obs-nodiv-sc-ppoclip"] = (
        "DEPO",
        {**OBS, "use_diversity": False, **SHARED_CRITIC, "use_two_side_clip": False},
    )
    # Confirmation: DEPO's defaults (DEPOConfig(), chosen from the screening) and the paper.
    # "depo" is the default of 2026-12-16 to 2026-12-18 (the confirmation's rows of that
    # name were trained with it): DEPOConfig() then, with the KL coefficient adapted on
    # the penalty's KL. Round 7 made "own_step" the default: DEPOConfig() is now
    # depo-default-klstep (checked below), and the variants derived from "default"
    # keep the settings they were run with.
    # Round 9 made kl_target_schedule the default: DEPOConfig() is now
    # depo-default-klstep-kltsched (checked below); "default" keeps the constant target.
    # Round 13 made grad_clip_scope="network" the default: DEPOConfig() is now
    # depo-default-clipnet (checked below); "default" keeps the one clip per member.
    default = {
        **PAPER,
        **DEFAULT_MECHANISMS,
        "kl_adaptation": "penalty",
        "kl_target_schedule": None,
        "grad_clip_scope": "member",
    }
    v["depo"] = ("DEPO", dict(default))
    # Round 3 (after the confirmation's seeds 0-1: the default's members stay ~0.003
    # apart, so Eq. 6 is one more member; IPPO's are ~3000x further and the average
    # loses): the default with room between its members. With kl_reference="behaviour"
    # the adapted KL penalty holds each member's mean KL(pi_i || pi_k) over the rows it
    # trains on near kl_target, so kl_target sets how far members may drift; "own"
    # removes the pull.
    for target in (0.03, 0.1):
        v[f"depo-default-kltarget{round(target * 100):02d}"] = (
            "DEPO",
            {**default, "kl_target": target},
        )
    v["depo-default-klown"] = ("DEPO", {**default, "kl_reference": "own"})
    # Added 2026-12-18 (after three 300k leaders lost at 1M): the default's KL
    # coefficients end the confirmation at 1.1-2.6 (per member, final checkpoints);
    # PPO's sat at 0.05-0.3 at 300k (ppo-noclip's logs). PPO's rule halves the
    # coefficient only where the KL is below kl_target / 2, and the KL to the behaviour
    # member keeps the gap between members that no step of member k removes (it reads
    # 0.009-0.019 per member and iteration): the coefficient can grow and hardly
    # shrink, 4-50x PPO's. The same default with the rule reading each member's own
    # step, KL(pi_k_old || pi_k), as PPO's rule reads PPO's; the penalty still pulls
    # toward the behaviour member, with that coefficient.
    v["depo-default-klstep"] = ("DEPO", {**default, "kl_adaptation": "own_step"})
    # Round 9 (added 2026-12-18): kl_target 0.1 learned fastest at 300k (round 3) and
    # swung late at 1M; the default with kl_target falling linearly from 0.1 to 0.01
    # over the first half of the confirmation's budget (kl_target_schedule), so that
    # its own-step adaptation holds each member's step at the default's 0.01 for the
    # second half. PPO has no kl_target schedule (RLlib's is a constant): the control is
    # PPO as the confirmation runs it.
    v["depo-default-klstep-kltsched"] = (
        "DEPO",
        {
            **v["depo-default-klstep"][1],
            "kl_target_schedule": [[0, 0.1], [CONFIRMATION_STEPS // 2, BASE["kl_target"]]],
        },
    )
    # Round 11 (added 2026-12-18): round 9's members flew apart while the target was
    # large and came back together as it fell (member_spread ~0.01 over the last 100
    # iterations); the same fall stretched over the whole 1M budget, so the target is
    # still 0.055 at 500k and reaches 0.01 only at the end (round 3's constant 0.1
    # swung late; this one shrinks the late steps, but later).
    v["depo-default-klstep-kltsched-long"] = (
        "DEPO",
        {
            **v["depo-default-klstep"][1],
            "kl_target_schedule": [[0, 0.1], [CONFIRMATION_STEPS, BASE["kl_target"]]],
        },
    )
    # Round 12 (added 2026-12-18): the ensemble's size. DEPOConfig()'s members end 1M
    # steps ~0.01 apart (member_spread), so Eq. 6 adds little to one member, and each
    # member's own rows are 1/K of the shared batch. The default with K = 3 (the paper's
    # Table 2 has K = 3 below K = 5 at its budget): 3 env copies (DEPO needs a multiple
    # of K), so RLlib's rollout fragment is 667 and an iteration samples 2001 steps, not
    # 2000 (0.05% more per iteration; the stop is the same 1M env steps).
    v["depo-default-k3"] = ("DEPO", {**v["depo-default-klstep-kltsched"][1], "num_policies": 3})
    # Round 13 (added 2026-12-22): the default with each member's actor clipped on its own
    # (grad_clip_scope="network"). With "member" one global-norm clip of 10 covers actor,
    # critic and DVN together, and the critic's squared error on raw returns is in the
    # hundreds early on (vf_loss 50-450 over iterations 1-50, ~1 by 400), so the critic's
    # gradient sets the actor's step then; the diagnosis 4. Never run alone on the
    # default (round 6's depo-all-no-klown-sc had it with diversity and tau 0.05).
    v["depo-default-clipnet"] = (
        "DEPO",
        {**v["depo-default-klstep-kltsched"][1], "grad_clip_scope": "network"},
    )
    assert v["depo-default-clipnet"][1] == {**PAPER, **DEFAULT_MECHANISMS}, (
        "depo-default-clipnet is no longer DEPOConfig()'s mechanisms"
    )
    # Round 14 (added 2026-12-22): return-based reward scaling (return_scaling=True,
    # rllib_depo.return_scaling), the one remedy not built before. Rewards the
    # learner trains on are divided by the running std of the discounted return (as
    # baselines' / SB3's VecNormalize and CleanRL's MuJoCo PPO do), so critics regress
    # returns of order one instead of the hundreds of raw MuJoCo returns; PPO gets the
    # same (ppo-retscale): a baseline setting is chosen for PPO.
    v["depo-default-clipnet-retscale"] = (
        "DEPO",
        {**v["depo-default-clipnet"][1], "return_scaling": True},
    )
    # Round 15 (added 2026-12-22): the ensemble acts in training (num_ensemble_envs=1).
    # Every round so far left the Eq. 6 average at or below its best member; where
    # members differ it falls where its best member walks (round 14's Walker2d seed 2),
    # on states no member's own rollouts visit. The default with a sixth env copy
    # driven by the ensemble (the Gaussian around the average mean, the members'
    # geometric-mean std): every member trains on those rows too (the shared batch,
    # ratio pi_k / pi_ensemble), each member's own rows drop from 1/5 to 1/6 of the
    # batch, and the env steps are the same 1M (2004 per iteration: 6 x 334).
    v["depo-default-clipnet-ensenv"] = (
        "DEPO",
        {**v["depo-default-clipnet"][1], "num_ensemble_envs": 1},
    )
    # Round 17 (added 2026-12-23): the ensemble ablated. DEPOConfig()'s mechanisms with
    # one member (K = 1) on PPO's 5 env copies x 400 steps: the same samples as PPO and
    # as K = 5, every row the member's own, so the shared batch, the KL to the behaviour
    # member and Eq. 6 have nothing to share. What is left is what DEPO adds to one
    # policy: the two-side clip (Eq. 18), the KL coefficient adapted on the member's own
    # step, the kl_target schedule 0.1 -> 0.01 and separate actor / critic clips. Does
    # the default's lead over PPO come from the ensemble or from those?
    v["depo-default-clipnet-k1"] = (
        "DEPO",
        {**v["depo-default-clipnet"][1], "num_policies": 1, "num_envs_per_env_runner": 5},
    )
    # Round 19 (a pilot, docs/learning.md): K = 1 with a constant kl_target 0.01, PPO's,
    # instead of the schedule 0.1 -> 0.01. Does the schedule make one member's std fall?
    v["depo-default-clipnet-k1-nokltsched"] = (
        "DEPO",
        {**v["depo-default-clipnet-k1"][1], "kl_target_schedule": None},
    )
    # Round 20 (pilots, docs/learning.md): K = 1 with one more of PPO's settings each,
    # to find what makes one member's std fall. (c) one global-norm clip over actor and
    # critic, as PPO's (the critic's gradient then shrinks the actor's step); (d) PPO's
    # clipped surrogate (Eq. 5) instead of the two-side clip (Eq. 18), which on
    # negative-advantage rows keeps a gradient down to ratio 0 where PPO's stops at
    # 1 - eps, and has none above 1 + eps where PPO's keeps one.
    v["depo-default-clipnet-k1-clipmember"] = (
        "DEPO",
        {**v["depo-default-clipnet-k1"][1], "grad_clip_scope": "member"},
    )
    v["depo-default-clipnet-k1-ppoclip"] = (
        "DEPO",
        {**v["depo-default-clipnet-k1"][1], "use_two_side_clip": False},
    )
    # Round 20's fallback pilot: both of PPO's settings at once.
    v["depo-default-clipnet-k1-clipmember-ppoclip"] = (
        "DEPO",
        {**v["depo-default-clipnet-k1-clipmember"][1], "use_two_side_clip": False},
    )
    # The precision A/B (issue: learner speed): the defaults under bf16 autocast.
    v["depo-bf16"] = ("DEPO", {**default, "learner_precision": "bf16"})
    v["ppo"] = ("PPO", dict(PPO_BASE))
    v["ppo-nokl"] = ("PPO", {**PPO_BASE, "use_kl_loss": False})
    # Round 3's control: kl_target also sets the size of each policy's step, so PPO
    # gets the same looser trust region as depo-default-kltarget10.
    v["ppo-kltarget10"] = ("PPO", {**PPO_BASE, "kl_target": 0.1})
    v["ppo-noclip"] = ("PPO", {**PPO_BASE, "grad_clip": None})
    # Round 4 (after the confirmation of kl_target 0.1: ahead at 300k, behind at 1M, its
    # in-training evaluations swinging late): Adam's step annealed linearly to 0 over the
    # confirmation's 1M env steps (RLlib's piecewise lr schedule), as OpenAI baselines'
    # ppo2 and CleanRL anneal MuJoCo PPO's. PPO gets the same schedule: the shared
    # settings are PPO's, so annealing counts for DEPO only against PPO annealed too.
    annealed = [[0, BASE["lr"]], [CONFIRMATION_STEPS, 0.0]]
    v["depo-default-kltarget10-lranneal"] = (
        "DEPO",
        {**default, "kl_target": 0.1, "lr": annealed},
    )
    v["ppo-lranneal"] = ("PPO", {**PPO_BASE, "lr": annealed})
    v["ppo-retscale"] = ("PPO", {**PPO_BASE, "return_scaling": True})
    v["ippo"] = ("IPPO", dict(PPO_BASE))
    # Round 20's last pilot: IPPO with one member on PPO's 5 env copies, i.e. DEPO's code
    # with every one of PPO's settings (PPO's surrogate, one clip per member, PPO's KL
    # rule and constant target, nothing shared): does it keep PPO's exploration noise?
    v["ippo-k1"] = ("IPPO", {**PPO_BASE, "num_policies": 1, "num_envs_per_env_runner": 5})
    # Round 21 (pilots, docs/learning.md): candidate (e), PPO's KL rule reading the last
    # minibatch's KL as RLlib's PPO does (kl_window="last") instead of the mean over the
    # iteration's minibatches: for ippo-k1 (then DEPO's code with RLlib PPO's rule as
    # RLlib has it), for K = 1 and for DEPOConfig() (K = 5).
    v["ippo-k1-kllast"] = ("IPPO", {**v["ippo-k1"][1], "kl_window": "last"})
    v["depo-default-clipnet-k1-kllast"] = (
        "DEPO",
        {**v["depo-default-clipnet-k1"][1], "kl_window": "last"},
    )
    v["depo-default-clipnet-kllast"] = (
        "DEPO",
        {**v["depo-default-clipnet"][1], "kl_window": "last"},
    )
    # Round 25 (docs/learning.md): the paper's "w/ Mask" (Table 4, Osband et al. 2016)
    # on DEPOConfig(): each member trains (actor, critic, KL) on its own random half of
    # the shared batch, drawn per iteration. The default's members end within a few
    # points of each other on most seeds, so Eq. 6 averages near-copies; do members
    # trained on different rows make errors the average cancels?
    v["depo-default-clipnet-mask"] = (
        "DEPO",
        {**v["depo-default-clipnet"][1], "use_bootstrap_masks": True, "bootstrap_mask_prob": 0.5},
    )
    # Round 28 (docs/learning.md, begun 2026-12-24): at 3M with a constant lr every
    # Hopper final checkpoint, DEPOConfig()'s and PPO's, scores below its 1M one (round
    # 26). Adam's step annealed linearly to 0 over the long phase's 3M env steps, for
    # DEPOConfig() and PPO alike (round 4 annealed over 1M, on an older default).
    annealed_long = [[0, BASE["lr"]], [3 * CONFIRMATION_STEPS, 0.0]]
    v["depo-default-clipnet-lranneal3m"] = (
        "DEPO",
        {**v["depo-default-clipnet"][1], "lr": annealed_long},
    )
    v["ppo-lranneal3m"] = ("PPO", {**PPO_BASE, "lr": annealed_long})
    # Round 30 (a pilot, docs/learning.md): round 28's annealed default with a floor of
    # 0.05 under each member's adapted KL coefficient (kl_coeff_min). Under annealing
    # member 0's coefficient fell from 0.17-0.49 to 1e-14 - 2e-11 over the last 30-50
    # iterations, and member_spread rose 2.8-5.1x on 4 of 6 trials. The floor is below
    # the coefficient's early range (0.08-1.6), so the trial should repeat round 28's
    # until late: does holding the coefficient keep the members together, and does it
    # change the final scores?
    v["depo-default-clipnet-lranneal3m-klmin"] = (
        "DEPO",
        {**v["depo-default-clipnet-lranneal3m"][1], "kl_coeff_min": 0.05},
    )
    return v


VARIANTS = _variants()

PHASES = {
    "screening": {
        "envs": ("Hopper", "Walker2d"),
        "steps": 300_000,
        "seeds": (0, 1),
        "eval_every": None,  # final checkpoints are what count
        # In the order they run: the baseline, each remedy, all of them, PPO, then
        # all-but-one (which remedy the combination needs).
        "variants": (
            # round 1: the baseline, all remedies, PPO, observation normalisation alone
            "depo-paper",
            "depo-all",
            "ppo",
            "depo-obsnorm",
            # round 2: what keeps DEPO behind PPO (see OBS above); the two candidates
            # for the defaults first
            "depo-obs-nodiv-sc",
            "depo-obs-bounded-sc",
            "depo-obs-nodiv",
            "depo-obs-nodiv-sc-ppoclip",
            "depo-obs-bounded",
            # round 3: the default with room between its members (see _variants)
            "depo-default-kltarget03",
            "depo-default-kltarget10",
            "depo-default-klown",
            "ppo-kltarget10",
            # each remedy alone, PPO's own settings
            "depo-klown",
            "depo-bounded",
            "depo-clipnet",
            "depo-tau05",
            "ppo-nokl",
            "ppo-noclip",
            # all but one
            "depo-all-no-obsnorm",
            "depo-all-no-klown",
            # added 2026-12-18: depo-all-no-klown with critics on the shared batch
            "depo-all-no-klown-sc",
            # added 2026-12-18: all but klown and one more (which remedy carries
            # depo-all-no-klown), before the remaining all-but-ones, which keep klown
            "depo-all-no-klown-no-obsnorm",
            "depo-all-no-klown-no-bounded",
            "depo-all-no-klown-no-clipnet",
            "depo-all-no-klown-no-tau05",
            "depo-all-no-bounded",
            "depo-all-no-clipnet",
            "depo-all-no-tau05",
        ),
    },
    # A minute's check of the whole pipeline (claims, Tune, final scores, report).
    "smoke": {
        "envs": ("Hopper",),
        "steps": 4000,
        "seeds": (0,),
        "eval_every": 1,
        "variants": ("depo-all", "ppo"),
    },
    # fp32 against bf16 autocast in the learner, DEPO's defaults, same seeds and budget.
    "precision": {
        "envs": ("Hopper",),
        "steps": 300_000,
        "seeds": (0, 1, 2),
        "eval_every": None,
        "variants": ("depo", "depo-bf16"),
    },
    "confirmation": {
        "envs": ("Hopper", "Walker2d"),
        "steps": CONFIRMATION_STEPS,
        "seeds": (0, 1, 2),
        "eval_every": 100,  # iterations (200k env steps): curves only
        # A trial takes ~85 min here, a session fits ~3-4: one experiment per seed, run
        # seed by seed, so each session's results are whole comparisons (DEPO's
        # defaults against PPO on one env and seed first) rather than 3 seeds of one.
        "per_seed": True,
        # depo-default-kltarget10 (added 2026-12-17): round 3's best screening variant
        # (kl_target 0.1 on the defaults), run on seeds 0-1 (seed 2 cannot change its
        # verdict); round 4's annealed pair runs before it, DEPO with PPO.
        "variants": (
            "depo",
            "ppo",
            "ippo",
            "depo-paper",
            "depo-default-kltarget10-lranneal",
            "ppo-lranneal",
            "depo-default-kltarget10",
            # Added 2026-12-18: screening round 5's leave-one-out depo-all-no-klown (the
            # observation filter, bounded diversity, separate clips and tau 0.05 on the
            # paper's mechanisms) reached 1.00 of PPO at 300k, the default 0.81. Run before
            # the remaining leave-one-outs: each of those keeps kl_reference="own", which
            # sank depo-all (their first, depo-all-no-obsnorm, scored 0.20).
            "depo-all-no-klown",
            # Added 2026-12-18: depo-all-no-klown-sc (the default with bounded diversity,
            # tau 0.05 and separate clips) led the screening's diversity variants at 300k.
            "depo-all-no-klown-sc",
            # Added 2026-12-18: the default with the KL coefficient adapted on each
            # member's own step (see _variants), screened at 1M directly (seed 0 first):
            # three 300k leaders did not hold at 1M.
            "depo-default-klstep",
            # Added 2026-12-18: depo-all-no-klown-sc with "own_step" adaptation, one
            # seed at 1M (the screening at 1M that round 6 recommended).
            "depo-all-no-klown-sc-klstep",
            # Added 2026-12-18 (round 9): the default with kl_target scheduled from 0.1
            # to 0.01 over the first 500k steps (see _variants).
            "depo-default-klstep-kltsched",
            # Added 2026-12-18 (round 11): the schedule's fall over the whole budget.
            "depo-default-klstep-kltsched-long",
            # Added 2026-12-18 (round 12): the default with K = 3 (see _variants).
            "depo-default-k3",
            # Added 2026-12-22 (round 13): the default with separate clips (see _variants).
            "depo-default-clipnet",
            # Added 2026-12-22 (round 14): return scaling on the default and on PPO.
            "depo-default-clipnet-retscale",
            "ppo-retscale",
            # Added 2026-12-22 (round 15): the Eq. 6 ensemble drives one env copy in
            # training (see _variants).
            "depo-default-clipnet-ensenv",
            # Added 2026-12-23 (round 17): the default with one member (see _variants).
            "depo-default-clipnet-k1",
            # Added 2026-12-23 (round 22): the default with kl_window="last", a
            # "candidate" on more-seeds' seeds 3-6; seeds 0-2 complete its 7.
            "depo-default-clipnet-kllast",
            # Added 2026-12-24 (round 25): the default with the paper's bootstrap masks.
            "depo-default-clipnet-mask",
        ),
        # --snapshot commits each trial's scored checkpoint (~1.2 MB DEPO, 0.4 MB PPO).
        "keep_final_checkpoints": True,
    },
    # Added 2026-12-18 (round 10): two more seeds of DEPOConfig() and PPO, the
    # confirmation's protocol, so that the two compare over seeds 0-4 ("pools_with":
    # the report's pooled table). Three seeds left DEPO level with PPO within noise.
    # No in-training evaluation: the confirmation's only drew curves.
    "more-seeds": {
        "envs": ("Hopper", "Walker2d"),
        "steps": CONFIRMATION_STEPS,
        # Seeds 5-6 added 2026-12-22 (round 16): DEPOConfig() and PPO only. Seeds 7-9
        # added 2026-12-24 (round 24): depo-default-clipnet-kllast only.
        "seeds": (3, 4, 5, 6, 7, 8, 9),
        "eval_every": None,
        "per_seed": True,
        # Added 2026-12-22: round 13 made depo-default-clipnet DEPOConfig(); its seeds
        # 3-4 against the same PPO seeds.
        # Added 2026-12-23 (round 18): round 17's K = 1 on seeds 3-6.
        "variants": (
            "depo-default-klstep-kltsched",
            "ppo",
            "depo-default-clipnet",
            "depo-default-clipnet-k1",
            # Added 2026-12-23 (round 19, a pilot): K = 1 without the kl_target schedule.
            "depo-default-clipnet-k1-nokltsched",
            # Added 2026-12-23 (round 20, pilots): K = 1 with PPO's clip scope, or with
            # PPO's surrogate.
            "depo-default-clipnet-k1-clipmember",
            "depo-default-clipnet-k1-ppoclip",
            "depo-default-clipnet-k1-clipmember-ppoclip",
            "ippo-k1",
            # Added 2026-12-23 (round 21, pilots): the KL rule on the last minibatch's KL.
            "ippo-k1-kllast",
            "depo-default-clipnet-k1-kllast",
            "depo-default-clipnet-kllast",
        ),
        "keep_final_checkpoints": True,
        "pools_with": "confirmation",
        # Rounds 17-18: the default (K = 5) against its K = 1 over the pooled seeds
        # (contrast_table); round 23: the default with kl_window="last" against it.
        "contrasts": (
            ("depo-default-clipnet", "depo-default-clipnet-k1"),
            ("depo-default-clipnet-kllast", "depo-default-clipnet"),
        ),
    },
    # Added 2026-12-24 (round 26): DEPOConfig() and PPO at three times the
    # confirmation's budget, the confirmation's seeds, Walker2d-v5 (where DEPO is level
    # with PPO at 1M) first. Nothing in either variant depends on the budget (the
    # kl_target schedule is in env steps and ends at 500k; lr is constant). DEPO's
    # trials repeat their confirmation trials' first 1M steps exactly; PPO's do not
    # (its confirmation seeds ran on an earlier, unrecorded CPU and drift from iteration
    # 2-5, counted from 0), so for PPO the two budgets are independent runs of one seed. No
    # in-training evaluation; the final checkpoints count.
    "long": {
        "envs": ("Walker2d", "Hopper"),
        "steps": 3 * CONFIRMATION_STEPS,
        "seeds": (0, 1, 2),
        "eval_every": None,
        "per_seed": True,
        # Added 2026-12-24 (round 27, a pilot): the paper's mechanisms (diversity on)
        # at 3M, where the paper puts the diversity term's effect; seed 0 first.
        # Round 28 (begun 2026-12-24): DEPOConfig() and PPO with lr annealed to 0 at
        # 3M; unlike the others these depend on the budget and share nothing with the
        # confirmation's trials past iteration 0.
        "variants": (
            "depo-default-clipnet",
            "ppo",
            "depo-paper",
            "depo-default-clipnet-lranneal3m",
            "ppo-lranneal3m",
            "depo-default-clipnet-lranneal3m-klmin",
        ),
        "keep_final_checkpoints": True,
    },
}


def experiment_name(env: str, variant: str, seed=None) -> str:
    """``{env}-{variant}``, or ``{env}-{variant}-seed{seed}`` in a per-seed phase."""
    return f"{env.lower()}-{variant}" + ("" if seed is None else f"-seed{seed}")


def make_config(env: str, variant: str, eval_every):
    """The AlgorithmConfig of one variant (seed set by Tune's grid)."""
    from rllib_depo import DEPOConfig, IPPOConfig, ppo_config_like

    algo, settings = VARIANTS[variant]
    settings = dict(settings)
    obs_filter = settings.pop("observation_filter", "NoFilter")
    precision = settings.pop("learner_precision", "fp32")
    # K members, one env copy each, plus the ensemble's, unless the variant sets its env
    # copies (depo-default-clipnet-k1: one member on PPO's 5); PPO and IPPO keep
    # NUM_POLICIES env copies.
    k = settings.pop("num_policies", NUM_POLICIES)
    n_envs = settings.pop("num_envs_per_env_runner", k + settings.get("num_ensemble_envs", 0))
    cls = IPPOConfig if algo == "IPPO" else DEPOConfig
    config = (
        cls()
        .environment(f"{env}-v5")
        .env_runners(
            num_env_runners=0, num_envs_per_env_runner=n_envs, observation_filter=obs_filter
        )
        .training(num_policies=k, **{**BASE, **settings})
        .learners(learner_precision=precision)
        .rl_module(model_config=dict(MODEL))
        .evaluation(
            evaluation_interval=eval_every,
            evaluation_duration=3,
            # One remote evaluation runner. It gets the training MeanStdFilter statistics
            # from rllib_depo's sync (observation_filter.sync_evaluation_connector_states);
            # RLlib's own sync lost them until 2026-12-18 (docs/learning.md, protocol).
            evaluation_num_env_runners=1 if eval_every else 0,
        )
    )
    return ppo_config_like(config) if algo == "PPO" else config


def build_experiment(phase: str, env: str, variant: str, seeds, name: str):
    from rllib_depo.tools.tuned_examples import Experiment

    spec = PHASES[phase]
    config = make_config(env, variant, spec["eval_every"]).to_dict()
    config["seed"] = {"grid_search": list(seeds)}
    algo = VARIANTS[variant][0]
    return Experiment(
        name=name,
        run=algo,
        env=f"{env}-v5",
        stop={"num_env_steps_sampled_lifetime": spec["steps"]},
        config=config,
        source=f"benchmarks/learning.py ({phase})",
    )


# ---- claims: which worker runs which experiment ----------------------------------


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError as e:
        return e.errno == errno.EPERM
    return True


@contextlib.contextmanager
def _locked(path):
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def held(phase_dir: str, name: str) -> bool:
    """Whether another live process holds experiment ``name`` (its claim file's pid)."""
    path = os.path.join(phase_dir, f".{name}.claim")
    try:
        pid = int(open(path).read().strip() or 0)
    except (FileNotFoundError, ValueError):
        return False
    return bool(pid) and pid != os.getpid() and _alive(pid)


def claim(phase_dir: str, name: str) -> bool:
    """Takes experiment ``name`` for this process unless a live process holds it."""
    os.makedirs(phase_dir, exist_ok=True)
    with _locked(os.path.join(phase_dir, ".claims.lock")):
        if held(phase_dir, name):
            return False
        with open(os.path.join(phase_dir, f".{name}.claim"), "w") as f:
            f.write(str(os.getpid()))
    return True


def selected(args, variant: str, seeds) -> bool:
    """Whether ``--variants`` and ``--seeds`` select the experiment of ``variant`` that
    trains ``seeds`` (training and ``--rescore`` alike)."""
    if args.variants and variant not in args.variants:
        return False
    return not args.seeds or set(seeds) <= set(args.seeds)


def release(phase_dir: str, name: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.remove(os.path.join(phase_dir, f".{name}.claim"))


# ---- final scores ----------------------------------------------------------------


def trial_dirs(exp_dir: str):
    return sorted(os.path.dirname(p) for p in glob.glob(os.path.join(exp_dir, "*", "result.json")))


def _last_result(trial_dir: str) -> dict:
    last = {}
    with open(os.path.join(trial_dir, "result.json")) as f:
        for line in f:
            with contextlib.suppress(json.JSONDecodeError):
                last = json.loads(line)
    return last


def final_scores(
    trial_dir: str, episodes: int, checkpoint=None, every_aggregation=True, explore=False
) -> dict:
    """The scores of checkpoint ``checkpoint`` (default: the trial's last): every member
    and aggregation (DEPO, IPPO; with ``every_aggregation=False`` only the Eq. 6
    ensemble) or the policy (PPO), ``episodes`` deterministic episodes each on one env
    copy, and each policy's per-episode returns (``explore``: sampled actions, as in
    training, instead of each policy's mean).

    Every policy meets the same start states: the runner reseeds its env (config seed
    10000; env seed 1,010,000, as RLlib's EnvRunner adds 1e6 where ``in_evaluation``)
    at each ``sample(num_episodes=...)``, so the i-th episode of every policy starts
    alike and policies can be compared episode by episode (paired)."""
    from rllib_depo.names import AGGREGATIONS, AVERAGE, ENSEMBLE_EVAL, EVAL_AGGREGATIONS
    from rllib_depo.tools.evaluation import CheckpointPolicy

    ckpt = os.path.join(
        trial_dir, checkpoint or sorted(glob.glob(os.path.join(trial_dir, "checkpoint_*")))[-1]
    )
    policy = CheckpointPolicy(ckpt, seed=10_000)  # evaluation episodes unseen in training
    try:
        if policy.is_depo:
            runs = {r.policy: r for r in policy.select_members(episodes, explore=explore)}
            if every_aggregation:
                for agg, name in zip(AGGREGATIONS, EVAL_AGGREGATIONS):
                    runs[name] = policy.run(episodes, aggregation=agg)
                runs[EXECUTED] = executed_ensemble(policy, episodes)
            else:
                runs[ENSEMBLE_EVAL] = policy.run(episodes, aggregation=AVERAGE, explore=explore)
        else:
            runs = {"policy": policy.run(episodes, explore=explore)}
    finally:
        policy.close()
    return {
        "checkpoint": os.path.basename(ckpt),
        "scores": {k: r.mean for k, r in runs.items()},
        EPISODES: {k: [round(x, 3) for x in r.returns] for k, r in runs.items()},
        LENGTHS: {k: r.lengths for k, r in runs.items()},
    }


# Eq. 6 over the actions members would execute (means clipped to the action bounds):
# `bounded_diversity`'s averaging. Scored for every DEPO / IPPO checkpoint; the same as
# "ensemble" where the run trained with bounded_diversity=True. Without diversity (or
# with it off in Eq. 19) training does not depend on the setting, so this is what the
# same run would score with bounded_diversity=True.
EXECUTED = "ensemble_executed"


# Each policy's per-episode returns and lengths (the i-th episodes start alike, see
# final_scores).
EPISODES, LENGTHS = "episode_returns", "episode_lengths"


def executed_ensemble(policy, episodes: int):
    module = policy.module
    before = module.bounded_diversity
    module.bounded_diversity = True
    try:
        return policy.run(episodes, aggregation="average")
    finally:
        module.bounded_diversity = before


def add_episode_returns(args) -> int:
    """Rescores the finished experiments of ``--phase`` (``--variants``) whose rows lack
    EPISODES (or EXECUTED) from the checkpoint each row names, and fills them in. Final
    scoring is deterministic (same checkpoint, same env seed), so the rescored means must
    equal the recorded ones: a mismatch stops with an error rather than mix two
    evaluations in one row."""
    count = 0
    names = [n for _, v, _, n in jobs(args.phase) if v in (args.variants or (v,))]
    for name in names:
        path = os.path.join(args.storage, args.phase, name, "final.json")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            final = json.load(f)
        changed = False
        for r, t in zip(final["rows"], trial_dirs(os.path.dirname(path))):
            if r.get(EPISODES) is not None and (r["algo"] == "PPO" or r.get(EXECUTED) is not None):
                continue
            scored = final_scores(t, final["episodes"], checkpoint=r["checkpoint"])
            for k, v in scored["scores"].items():
                old = (
                    r["members"][int(k[len("member_") :])] if k.startswith("member_") else r.get(k)
                )
                if old is not None and abs(old - v) > 1e-6 * max(1.0, abs(old)):
                    raise SystemExit(
                        f"{path} seed {r['seed']}: rescoring {k} gave {v!r}, the row has "
                        f"{old!r}; final scoring is not reproducible here, not mixing them."
                    )
            if r["algo"] != "PPO":
                r[EXECUTED] = scored["scores"][EXECUTED]
            r[EPISODES], r[LENGTHS] = scored[EPISODES], scored[LENGTHS]
            changed = True
            count += 1
            print(
                f"{os.path.basename(os.path.dirname(path))} seed {r['seed']}: rescored, same means",
                flush=True,
            )
        if changed:
            with open(path, "w") as f:
                json.dump(final, f, indent=1)
    return count


def row(phase: str, env: str, variant: str, seed, env_steps: int, scores: dict) -> dict:
    """One row of docs/learning.json (null where a column does not apply)."""
    members = [v for k, v in sorted(scores.items()) if k.startswith("member_")]
    algo = VARIANTS[variant][0]
    get = scores.get
    return {
        "phase": phase,
        "env": f"{env}-v5",
        "algo": algo,
        "preset": variant,
        "seed": seed,
        "env_steps": env_steps,
        "ensemble": get("ensemble"),
        EXECUTED: get(EXECUTED),
        "elite": get("elite"),
        "median": get("median"),
        "voting": get("voting"),
        "mean_member": sum(members) / len(members) if members else None,
        "best_member": max(members) if members else None,
        "members": members or None,
        "policy": get("policy"),
    }


def finish(phase: str, env: str, variant: str, exp_dir: str, episodes: int) -> None:
    """Final scores of every trial of a finished experiment -> ``final.json``."""
    rows = []
    for t in trial_dirs(exp_dir):
        last = _last_result(t)
        seed = (last.get("config") or {}).get("seed")
        if seed is None:
            with open(os.path.join(t, "params.json")) as f:
                seed = json.load(f).get("seed")
        start = time.time()
        scored = final_scores(t, episodes)
        r = row(
            phase,
            env,
            variant,
            seed,
            int(last.get("num_env_steps_sampled_lifetime", 0)),
            scored["scores"],
        )
        r["checkpoint"] = scored["checkpoint"]
        r[EPISODES], r[LENGTHS] = scored[EPISODES], scored[LENGTHS]
        r["code"] = CODE_VERSION
        r["cpu"] = CPU_MODEL
        r["train_time_s"] = round(float(last.get("time_total_s", 0.0)), 1)
        r["eval_time_s"] = round(time.time() - start, 1)
        rows.append(r)
        print(
            f"{experiment_name(env, variant)} seed {seed}: {json.dumps(scored['scores'])}",
            flush=True,
        )
    with open(os.path.join(exp_dir, "final.json"), "w") as f:
        json.dump({"episodes": episodes, "rows": rows}, f, indent=1)


# ---- rescoring -------------------------------------------------------------------
# `--rescore N`: each finished experiment's scored checkpoints again with N episodes
# per policy, the Eq. 6 ensemble and every member (PPO: its policy), since 10 episodes
# leave "ensemble - best member" one standard error wide of about the gap itself. Same
# env seed as the final scores, so the first 10 of the N episodes must repeat the
# recorded ones (checked: a mismatch stops). Written per experiment, at once, to
# benchmarks/study/{phase}/rescored_{N}/{name}.json (to commit); the command resumes.
# With --rescore-explore the policies sample their actions, as in training (the Eq. 6
# ensemble with its Eq. 6 variance, sum sigma_k^2 / K^2), into rescored_explore_{N}/:
# a diagnostic of the deterministic scores, never mixed with them.


def _rescored_path(phase: str, name: str, episodes: int, explore: bool = False) -> str:
    folder = f"rescored_explore_{episodes}" if explore else f"rescored_{episodes}"
    return os.path.join(SNAPSHOT, phase, folder, name + ".json")


def _final_rows(args, name: str):
    """The rows of finished experiment ``name``: the storage's final.json, else the snapshot."""
    for path in (
        os.path.join(args.storage, args.phase, name, "final.json"),
        os.path.join(SNAPSHOT, args.phase, name + ".json"),
    ):
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)["rows"]
    raise SystemExit(f"{name} has no final scores in {args.storage} or {SNAPSHOT}.")


def _scored_trials(args, name: str, rows):
    """The trial folders that hold each row's checkpoint: the storage's, else the kept
    archive's (``benchmarks/study/{phase}/final/``), unpacked below ``{storage}/{phase}/kept``."""
    import tarfile

    trials = trial_dirs(os.path.join(args.storage, args.phase, name))
    if not trials:
        archive = _final_archive(args.phase, name)
        if not os.path.exists(archive):
            raise SystemExit(
                f"{name}: no trial in {args.storage} and no kept checkpoint {archive}: "
                "nothing to rescore it from."
            )
        kept = os.path.join(args.storage, args.phase, "kept")
        if not os.path.isdir(os.path.join(kept, name)):
            with tarfile.open(archive) as tar:
                tar.extractall(kept, filter="data")
        trials = sorted(
            os.path.dirname(p) for p in glob.glob(os.path.join(kept, name, "*", "params.json"))
        )
    if len(trials) != len(rows):
        raise SystemExit(f"{name}: {len(rows)} rows but {len(trials)} trial folders {trials}.")
    return trials


def check_repeats(name: str, row: dict, rescored: dict, anywhere: bool = False) -> bool:
    """Whether the first episodes of each rescored policy are the recorded ones (same
    checkpoint, same env seed, deterministic actions). On the CPU model that scored
    ``row`` they must be: a mismatch stops rather than report two different
    evaluations as one. Scored on another (or an unrecorded) model, episodes diverge
    from rounding alone; ``anywhere`` then keeps the rescore as a fresh draw from the
    same start states (False returned, and recorded in the rescored file)."""
    scored_on = row.get("cpu")
    for k, old in (row.get(EPISODES) or {}).items():
        if k not in rescored:
            continue
        new = rescored[k][: len(old)]
        if any(abs(a - b) > 2e-3 + 1e-6 * abs(a) for a, b in zip(old, new)):  # 3 decimals kept
            if anywhere and scored_on != CPU_MODEL:
                return False
            where = (
                f"on this CPU ({CPU_MODEL}), which scored them: final scoring is not "
                "reproducible here"
                if scored_on == CPU_MODEL
                else f"scored on {scored_on or 'an unrecorded CPU'}, rescored on {CPU_MODEL}: "
                "rounding differs between CPU models and chaotic episodes diverge; rescore "
                "on the scoring machine, or pass --rescore-anywhere to keep all N episodes "
                "as a fresh draw from the same start states"
            )
            raise SystemExit(
                f"{name} seed {row['seed']}: {k}'s rescored episodes {new} do not repeat the "
                f"recorded {old} ({where}); not mixing them."
            )
    return True


def rescore(args) -> int:
    """Rescores (see above) the finished experiments of ``--phase`` (``--variants``,
    ``--seeds``) that have no ``rescored_{N}`` file yet and that no live process holds."""
    n, count = args.rescore, 0
    phase_dir = os.path.join(args.storage, args.phase)
    for _, variant, seeds, name in jobs(args.phase):
        out = _rescored_path(args.phase, name, n, args.rescore_explore)
        if not selected(args, variant, seeds):
            continue
        lock = name + (".rescore_explore" if args.rescore_explore else ".rescore")
        if os.path.exists(out) or not done(args, name) or not claim(phase_dir, lock):
            continue
        try:
            start, rows = time.time(), _final_rows(args, name)
            rescored = []
            for r, t in zip(rows, _scored_trials(args, name, rows)):
                scored = final_scores(
                    t,
                    n,
                    checkpoint=r["checkpoint"],
                    every_aggregation=False,
                    explore=args.rescore_explore,
                )
                # Sampled actions cannot repeat the deterministic episodes: not checked
                # (recorded as null).
                repeats = None
                if not args.rescore_explore:
                    repeats = check_repeats(name, r, scored[EPISODES], args.rescore_anywhere)
                keep = ("phase", "env", "algo", "preset", "seed", "env_steps", "checkpoint")
                rescored.append(
                    {k: r[k] for k in keep}
                    | {EPISODES: scored[EPISODES], LENGTHS: scored[LENGTHS]}
                    | {"cpu": CPU_MODEL, "repeats_recorded": repeats}
                    | ({"explore": True} if args.rescore_explore else {})
                )
            os.makedirs(os.path.dirname(out), exist_ok=True)
            with open(out + ".part", "w") as f:
                json.dump({"episodes": n, "rows": rescored}, f, separators=(",", ":"))
            os.replace(out + ".part", out)
            count += 1
            print(f"{name}: rescored with {n} episodes in {time.time() - start:.0f} s", flush=True)
        finally:
            release(phase_dir, lock)
    return count


def load_rescored(phase: str, explore: bool = False):
    """``{N: rows}`` of every ``--rescore N`` of ``phase`` (committed files; ``explore``:
    of every ``--rescore N --rescore-explore``)."""
    out = {}
    folders = "rescored_explore_*" if explore else "rescored_[0-9]*"
    for path in sorted(glob.glob(os.path.join(SNAPSHOT, phase, folders, "*.json"))):
        with open(path) as f:
            data = json.load(f)
        out.setdefault(data["episodes"], []).extend(data["rows"])
    return out


def scores_from_episodes(r: dict) -> dict:
    """A rescored row with the table's columns, means of its per-episode returns
    (n/a for the policies rescoring does not run)."""
    mean = {k: sum(v) / len(v) for k, v in r[EPISODES].items()}
    members = [v for k, v in mean.items() if k.startswith("member_")]
    return r | {
        "ensemble": mean.get("ensemble"),
        "policy": mean.get("policy"),
        "mean_member": sum(members) / len(members) if members else None,
        "best_member": max(members) if members else None,
    }


# ---- workers ---------------------------------------------------------------------


def jobs(phase: str):
    """``(env, variant, seeds, experiment name)`` in the order the workers take them:
    variant by variant (each env), or in a ``per_seed`` phase seed by seed, and in each
    seed the variants two at a time (what the two workers run together) env by env:
    DEPO with PPO on Hopper, then on Walker2d, then the next two variants."""
    spec = PHASES[phase]
    if spec.get("per_seed"):
        v = spec["variants"]
        return [
            (env, variant, (s,), experiment_name(env, variant, s))
            for s in spec["seeds"]
            for pair in (v[i : i + 2] for i in range(0, len(v), 2))
            for env in spec["envs"]
            for variant in pair
        ]
    return [
        (env, v, spec["seeds"], experiment_name(env, v))
        for v in spec["variants"]
        for env in spec["envs"]
    ]


def worker(args) -> int:
    import ray
    import torch

    from rllib_depo.tools.runner import run_experiment, unfinished

    # One core per worker: the final scores run in this process, and two workers with
    # torch's default of one thread per core each spin on each other's cores (measured:
    # a 10-policy final scoring took over 15 min with 2 threads per worker, 0.5-3 min
    # with training beside it). Ray gives its trial actors one thread already.
    torch.set_num_threads(1)

    phase_dir = os.path.join(args.storage, args.phase)
    ray.init(
        address="local",
        num_cpus=2 if PHASES[args.phase]["eval_every"] else 1,
        include_dashboard=False,
        log_to_driver=False,
    )
    try:
        for env, variant, seeds, name in jobs(args.phase):
            if not selected(args, variant, seeds):
                continue
            exp_dir = os.path.join(phase_dir, name)
            if done(args, name) or not claim(phase_dir, name):
                continue
            try:
                start = time.time()
                if restore_unfinished(phase_dir, args.phase, name):
                    print(f"{name}: continuing from an earlier session's archive", flush=True)
                exp = build_experiment(args.phase, env, variant, seeds, name)
                grid = run_experiment(
                    exp,
                    storage_path=phase_dir,
                    checkpoint_freq=args.checkpoint_freq,
                    resume=True,
                    num_to_keep=2,
                )
                if unfinished(grid, exp.stop) or grid.errors:
                    print(
                        f"{name}: trial(s) unfinished or failed; run the same command to continue.",
                        flush=True,
                    )
                    return 1
                finish(args.phase, env, variant, exp_dir, args.final_episodes)
                print(f"{name}: done in {time.time() - start:.0f} s", flush=True)
            finally:
                release(phase_dir, name)
    finally:
        ray.shutdown()
    return 0


def run_workers(args) -> int:
    """``--workers N``: N worker processes, each logging to ``{phase}/worker_{i}.log``."""
    phase_dir = os.path.join(args.storage, args.phase)
    os.makedirs(phase_dir, exist_ok=True)
    procs = []
    for i in range(args.workers):
        log = open(os.path.join(phase_dir, f"worker_{i}.log"), "a")
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            "--phase",
            args.phase,
            "--worker",
            "--storage",
            args.storage,
            "--checkpoint-freq",
            str(args.checkpoint_freq),
            "--final-episodes",
            str(args.final_episodes),
        ]
        if args.rescore:
            cmd += ["--rescore", str(args.rescore)]
        if args.rescore_anywhere:
            cmd.append("--rescore-anywhere")
        if args.rescore_explore:
            cmd.append("--rescore-explore")
        if args.variants:
            cmd += ["--variants", *args.variants]
        if args.seeds:
            cmd += ["--seeds", *map(str, args.seeds)]
        procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT))
        time.sleep(5)  # let the first claim its experiment before the next starts
    return max(p.wait() for p in procs)


def status(args) -> str:
    phase_dir = os.path.join(args.storage, args.phase)
    lines = []
    for _, _, _, name in jobs(args.phase):
        exp_dir = os.path.join(phase_dir, name)
        if done(args, name):
            state = "done"
        else:
            steps = [
                _last_result(t).get("num_env_steps_sampled_lifetime", 0)
                for t in trial_dirs(exp_dir)
            ]
            state = f"{len(steps)} trial(s) started, env steps {steps}" if steps else "not started"
            if not steps and os.path.exists(_archive(args.phase, name)):
                state = "unfinished in an earlier session: continues from its archive"
        lines.append(f"{name:38s} {state}")
    return "\n".join(lines)


# ---- report ----------------------------------------------------------------------


def done(args, name: str) -> bool:
    """Finished here (final.json in the storage) or in an earlier session (snapshot)."""
    return os.path.exists(
        os.path.join(args.storage, args.phase, name, "final.json")
    ) or os.path.exists(os.path.join(SNAPSHOT, args.phase, name + ".json"))


# The per-iteration values a snapshot keeps (result keys, "/" for nesting).
CURVE_KEYS = {
    "steps": "num_env_steps_sampled_lifetime",
    "train_return": "env_runners/episode_return_mean",
    "member_spread": "learners/default_policy/member_spread",
    "diversity": "learners/default_policy/diversity_reward_mean",
    "similarity": "learners/default_policy/objective_similarity",
    "out_of_bounds": "learners/default_policy/means_out_of_bounds",
    # the members' mean exploration noise (added 2026-12-23, round 18; None before)
    "action_std": "learners/default_policy/action_std",
    # return_scaling's divisor (round 14's variants; None elsewhere)
    "return_scale": "learners/default_policy/return_scale",
    "eval_ensemble": "evaluation/ensemble/episode_return_mean",
    "eval_policy": "evaluation/env_runners/episode_return_mean",
}


def _curve(trial_dir: str) -> dict:
    # A trial resumed from a checkpoint writes the iterations after that checkpoint
    # again: keep each iteration's last row (the resumed run's), in iteration order.
    by_iteration = {}
    with open(os.path.join(trial_dir, "result.json")) as f:
        for line in f:
            with contextlib.suppress(json.JSONDecodeError):
                row = json.loads(line)
                by_iteration[row["training_iteration"]] = row
    rows = [by_iteration[i] for i in sorted(by_iteration)]

    def value(v):
        return round(v, 5) if isinstance(v, (int, float)) and math.isfinite(v) else None

    def get(r, path):
        for part in path.split("/"):
            r = r.get(part) if isinstance(r, dict) else None
        return value(r)

    out = {name: [get(r, key) for r in rows] for name, key in CURVE_KEYS.items()}
    members = sorted(
        {
            k
            for r in rows
            for k in (r.get("env_runners") or {})
            if k.endswith("/episode_return_mean") and k.startswith("member_")
        }
    )
    # Member keys are flat ("member_0/episode_return_mean" inside env_runners), not nested:
    # read them whole (before 2026-12-22 this split them on "/" and kept only None).
    out["members"] = {
        m.split("/")[0]: [value((r.get("env_runners") or {}).get(m)) for r in rows] for m in members
    }

    # Each member's adapted KL coefficient and its KL term (added 2026-12-24, round 30;
    # absent before), to 5 significant digits: a coefficient halved toward 0 (round 28's
    # 1e-14) would round to 0 at 5 decimals.
    def significant(v):
        return float(f"{v:.5g}") if isinstance(v, (int, float)) and math.isfinite(v) else None

    learner = [(r.get("learners") or {}).get("default_policy") or {} for r in rows]
    for curve, suffix in (("kl_coeff", "/kl_coeff"), ("kl", "/kl")):
        keys = sorted(
            {k for d in learner for k in d if k.startswith("member_") and k.endswith(suffix)}
        )
        out[curve] = {k.split("/")[0]: [significant(d.get(k)) for d in learner] for k in keys}
    return out


def snapshot(args) -> int:
    """Copies every finished experiment's rows and curves into SNAPSHOT (to commit)."""
    count = 0
    for phase in PHASES:
        for path in sorted(glob.glob(os.path.join(args.storage, phase, "*", "final.json"))):
            exp_dir = os.path.dirname(path)
            with open(path) as f:
                final = json.load(f)
            final["curves"] = {os.path.basename(t): _curve(t) for t in trial_dirs(exp_dir)}
            os.makedirs(os.path.join(SNAPSHOT, phase), exist_ok=True)
            with open(os.path.join(SNAPSHOT, phase, os.path.basename(exp_dir) + ".json"), "w") as f:
                json.dump(final, f, separators=(",", ":"))
            with contextlib.suppress(FileNotFoundError):
                os.remove(_archive(phase, os.path.basename(exp_dir)))
            if PHASES[phase].get("keep_final_checkpoints"):
                archive_final(phase, exp_dir, final["rows"])
            count += 1
    return count


def _final_archive(phase: str, name: str) -> str:
    return os.path.join(SNAPSHOT, phase, "final", name + ".tar.gz")


def archive_final(phase: str, exp_dir: str, rows) -> bool:
    """Packs the checkpoint each row was scored from (and the trial's params.json) into
    ``benchmarks/study/{phase}/final/{name}.tar.gz``, once: the study's trained policies
    outlive the storage, so a later session can score them again (unpack, then
    ``rllib-depo evaluate {trial}/{checkpoint}``; the row names the checkpoint)."""
    import tarfile

    name = os.path.basename(exp_dir)
    path = _final_archive(phase, name)
    if os.path.exists(path):
        return False
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with tarfile.open(path + ".part", "w:gz") as tar:
        for r, t in zip(rows, trial_dirs(exp_dir)):
            for part in (r["checkpoint"], "params.json"):
                tar.add(
                    os.path.join(t, part), arcname=os.path.join(name, os.path.basename(t), part)
                )
    os.replace(path + ".part", path)
    return True


# Unfinished experiments travel to the next session as archives (`--snapshot`): their
# trials' checkpoints and Tune's state, unpacked into the storage by the worker
# that takes the experiment, which then continues it from those checkpoints.
def _archive(phase: str, name: str) -> str:
    return os.path.join(SNAPSHOT, phase, "unfinished", name + ".tar.gz")


def _up_to_date(archive: str, folder: str) -> bool:
    """True if ``archive`` exists and is newer than every file below ``folder`` (files
    unpacked from it keep their packed times, older than the archive)."""
    if not os.path.exists(archive):
        return False
    newest = max(
        (os.path.getmtime(os.path.join(d, f)) for d, _, files in os.walk(folder) for f in files),
        default=0.0,
    )
    return os.path.getmtime(archive) >= newest


def archive_unfinished(args) -> int:
    """Packs every started, unfinished experiment of the storage that no live process
    holds (its trials' results and checkpoints, the 2 newest each, and Tune's state: the
    newest checkpoint Tune's state knows is among them) into
    ``benchmarks/study/{phase}/unfinished``; one that has not run since its archive was
    written keeps that archive (no change to commit)."""
    import tarfile

    count = 0
    for phase in PHASES:
        for exp_dir in sorted(glob.glob(os.path.join(args.storage, phase, "*", ""))):
            exp_dir = exp_dir.rstrip(os.sep)
            name = os.path.basename(exp_dir)
            if os.path.exists(os.path.join(exp_dir, "final.json")):
                continue
            if not glob.glob(os.path.join(exp_dir, "*", "checkpoint_*")):
                continue
            if held(os.path.dirname(exp_dir), name):
                # still training: its archive is written at a snapshot after it stops
                print(f"{phase}/{name}: still running (a live process holds it), not archived")
                continue
            if _up_to_date(_archive(phase, name), exp_dir):
                continue  # nothing ran since it was packed (or unpacked): keep the file as is
            os.makedirs(os.path.dirname(_archive(phase, name)), exist_ok=True)
            with tarfile.open(_archive(phase, name), "w:gz") as tar:
                tar.add(exp_dir, arcname=name)
            count += 1
    return count


def restore_unfinished(phase_dir: str, phase: str, name: str) -> bool:
    """Unpacks an earlier session's archive of experiment ``name`` unless the storage
    has the experiment already; True if it did.

    An archive from before ``kl_adaptation`` existed (its trials' params.json lack the
    key) is not resumed: Tune resumes a trial from the config it stored, and without
    the key DEPOConfig() would give the trial today's default ("own_step") in place of
    the "penalty" rule it was trained with. Such an experiment starts afresh."""
    import tarfile

    path = _archive(phase, name)
    if os.path.exists(os.path.join(phase_dir, name)) or not os.path.exists(path):
        return False
    with tarfile.open(path) as tar:
        params = [m for m in tar.getmembers() if m.name.endswith("/params.json")]
        stale = [m.name for m in params if "kl_adaptation" not in json.load(tar.extractfile(m))]
        if stale:
            print(
                f"{name}: the archive {path} predates kl_adaptation ({stale[0]} lacks it); "
                "resuming would change its KL rule mid-run, so it starts afresh",
                flush=True,
            )
            return False
        tar.extractall(phase_dir, filter="data")
    return True


def load_rows(storage: str):
    """Every finished experiment's rows: this storage's, and earlier sessions' snapshots
    (the storage's where both hold an experiment), phase by phase and experiment by
    experiment in name order, so that the order does not depend on what the storage
    holds (docs/learning.json's diffs then show only new rows)."""
    rows = []
    for phase in PHASES:
        found = {
            os.path.basename(path)[:-5]: path
            for path in glob.glob(os.path.join(SNAPSHOT, phase, "*.json"))
        }
        for path in glob.glob(os.path.join(storage, phase, "*", "final.json")):
            found[os.path.basename(os.path.dirname(path))] = path
        for name in sorted(found):
            with open(found[name]) as f:
                rows += json.load(f)["rows"]
    return rows


def _stats(values):
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return None
    m = sum(values) / len(values)
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / len(values)), len(values)


def _fmt(s):
    """``mean +- std`` over seeds; the value alone for one seed."""
    if s is None:
        return "n/a"
    return f"{s[0]:.0f}" if s[2] == 1 else f"{s[0]:.0f} +- {s[1]:.0f}"


COLUMNS = (
    "ensemble",
    EXECUTED,
    "elite",
    "median",
    "voting",
    "mean_member",
    "best_member",
    "policy",
)


def table(rows, phase: str) -> str:
    out = [
        "| env | variant | seeds | " + " | ".join(COLUMNS) + " | ensemble - best member |",
        "|" + " --- |" * (len(COLUMNS) + 4),
    ]
    spec = PHASES[phase]
    for env in spec["envs"]:
        for variant in spec["variants"]:
            sel = [
                r
                for r in rows
                if r["phase"] == phase and r["env"] == f"{env}-v5" and r["preset"] == variant
            ]
            if not sel:
                continue
            gap = _stats(
                [r["ensemble"] - r["best_member"] for r in sel if r["ensemble"] is not None]
            )
            out.append(
                f"| {env}-v5 | {variant} | {len(sel)} | "
                + " | ".join(_fmt(_stats([r.get(c) for r in sel])) for c in COLUMNS)
                + f" | {_fmt(gap)} |"
            )
    return "\n".join(out)


def _mean_se(xs):
    """Mean and standard error (sample std / sqrt(n)) of per-episode values."""
    n = len(xs)
    m = sum(xs) / n
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1) / n) if n > 1 else float("nan")
    return m, se


def _difference(xa, xb):
    """d = mean(xa) - mean(xb) and its standard error as a difference of two independent
    means, sqrt(se_a^2 + se_b^2), with the sign of d where |d| > 2 SE (0 otherwise, and
    0 with fewer than two values a side: no standard error)."""
    (ma, sa), (mb, sb) = _mean_se(xa), _mean_se(xb)
    d, se = ma - mb, math.hypot(sa, sb)
    sign = 0 if min(len(xa), len(xb)) < 2 or abs(d) <= 2 * se else (1 if d > 0 else -1)
    return ma, mb, d, se, sign


def member_keys(ep: dict) -> list:
    """The members' keys of a row's per-episode returns, in member order."""
    return sorted((k for k in ep if k.startswith("member_")), key=lambda k: int(k[7:]))


def held_out_best(ep: dict, members) -> list:
    """The best member's returns with no selection bias, by 2-fold cross-fitting: the
    member with the highest mean on the even-numbered episodes is scored on the odd ones,
    and the one best on the odd episodes is scored on the even ones. Each episode's value
    thus comes from a member chosen without seeing that episode, unlike ``best_member``
    (the max of K means on the very episodes it reports, biased upwards when members are
    close). Paired with the other policies episode by episode, like them."""
    n = len(ep[members[0]])
    halves = (range(0, n, 2), range(1, n, 2))
    pick = [max(members, key=lambda k: sum(ep[k][i] for i in half)) for half in halves]
    # episode i (in half i % 2) takes the member chosen on the other half
    return [ep[pick[1 - i % 2]][i] for i in range(n)]


def paired_table(rows, phase: str) -> str:
    """Per trial, from the per-episode returns (EPISODES): every policy of a checkpoint,
    and PPO's of the same seed, met the same start states (see final_scores), so the
    differences are taken episode by episode; +- is one standard error over episodes."""
    sel = [r for r in rows if r["phase"] == phase and r.get(EPISODES)]
    if not sel:
        return ""
    # The comparison is with plain PPO ("ppo"), not its variants (ppo-kltarget10, ...).
    ppo = {(r["env"], r["seed"]): r[EPISODES]["policy"] for r in sel if r["preset"] == "ppo"}

    def fmt(xs):
        m, se = _mean_se(xs)
        return f"{m:.0f} +- {se:.0f}"

    def diff(a, b):
        return fmt([x - y for x, y in zip(a, b)])

    out = [
        "| env | variant | seed | ensemble (PPO: policy) | best member | "
        "ensemble - best member | ensemble - mean member | episodes ensemble >= best member "
        "| best member, held out | ensemble - best member, held out "
        "| ensemble - PPO, same seed |",
        "|" + " --- |" * 11,
    ]
    for r in sorted(sel, key=lambda r: (r["env"], r["seed"], r["preset"])):
        ep = r[EPISODES]
        base = ppo.get((r["env"], r["seed"]))
        if r["algo"] == "PPO":
            out.append(
                f"| {r['env']} | {r['preset']} | {r['seed']} | {fmt(ep['policy'])} "
                "| n/a | n/a | n/a | n/a | n/a | n/a | n/a |"
            )
            continue
        members = member_keys(ep)
        best = max(members, key=lambda k: sum(ep[k]))
        ens = ep["ensemble"]
        mean_member = [sum(ep[k][i] for k in members) / len(members) for i in range(len(ens))]
        wins = sum(e >= b for e, b in zip(ens, ep[best]))
        held = held_out_best(ep, members)
        out.append(
            f"| {r['env']} | {r['preset']} | {r['seed']} | {fmt(ens)} | {best}: {fmt(ep[best])} "
            f"| {diff(ens, ep[best])} | {diff(ens, mean_member)} | {wins} of {len(ens)} "
            f"| {fmt(held)} | {diff(ens, held)} | {diff(ens, base) if base else 'n/a'} |"
        )
    return "\n".join(out)


def pooled_table(rows, phase: str) -> str:
    """A ``pools_with`` phase's variants over its seeds and the other phase's: per env,
    the per-seed scores, the ratio of means to PPO's, and d = mean ensemble - mean PPO
    policy with the standard error of a difference of two independent means,
    sqrt(se_A^2 + se_P^2) (``_mean_se`` over seeds; a seed pairs only the
    evaluation start states, not the two algorithms' training), both over the seeds
    that the variant and PPO both finished (PPO may have run seeds the variant has not
    yet). The verdict is round 10's rule (docs/learning.md): "ahead" if d > 2 SE,
    "behind" if d < -2 SE, else "level". The last column is target (2) without
    selection bias: per seed, the ensemble's mean return minus its held-out best
    member's (``held_out_best``) on the same episodes, then mean +- standard error over
    the variant's seeds (n/a where a row has no per-episode returns)."""
    spec = PHASES[phase]
    phases = (spec["pools_with"], phase)
    out = [
        "| env | variant | seeds | per seed (PPO: policy) | mean | / PPO (same seeds) "
        "| d = mean - PPO +- SE | verdict | ensemble - best member, per seed "
        "| ensemble - best member held out, over seeds |",
        "|" + " --- |" * 10,
    ]

    def held_out_gap(r):
        ep = r.get(EPISODES)
        if not ep:
            return None
        held = held_out_best(ep, member_keys(ep))
        return sum(ep["ensemble"]) / len(ep["ensemble"]) - sum(held) / len(held)

    def pick(env, variant):
        sel = [
            r
            for r in rows
            if r["phase"] in phases and r["env"] == f"{env}-v5" and r["preset"] == variant
        ]
        return sorted(sel, key=lambda r: r["seed"])

    for env in spec["envs"]:
        ppo = {r["seed"]: r["policy"] for r in pick(env, "ppo")}
        for variant in spec["variants"]:
            sel = pick(env, variant)
            if not sel:
                continue
            is_ppo = VARIANTS[variant][0] == "PPO"
            xs = [r["policy"] if is_ppo else r["ensemble"] for r in sel]
            seeds = "/".join(str(r["seed"]) for r in sel)
            mean, se = _mean_se(xs)
            cells = [" / ".join(f"{x:.0f}" for x in xs), f"{mean:.0f}"]
            if is_ppo or not ppo:
                cells += ["1" if is_ppo else "n/a", "n/a", "n/a", "n/a", "n/a"]
            else:
                both = [r for r in sel if r["seed"] in ppo]
                mean, ppo_mean, d, se, sign = _difference(
                    [r["ensemble"] for r in both], [ppo[r["seed"]] for r in both]
                )
                verdict = "n/a (one seed)" if len(both) < 2 else ("level", "ahead", "behind")[sign]
                gaps = " / ".join(f"{r['ensemble'] - r['best_member']:+.0f}" for r in sel)
                held = [held_out_gap(r) for r in sel]
                if None in held:
                    held_cell = "n/a"
                else:
                    held_mean, held_se = _mean_se(held)
                    held_cell = f"{held_mean:+.0f} +- {held_se:.0f} ({len(held)} seeds)"
                cells += [
                    f"{mean / ppo_mean:.2f}x",
                    f"{d:+.0f} +- {se:.0f}",
                    verdict,
                    gaps,
                    held_cell,
                ]
            out.append(f"| {env}-v5 | {variant} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def contrast_table(rows, phase: str) -> str:
    """A ``pools_with`` phase's ``contrasts``, pairs (A, B) of ensemble variants: per env,
    over the seeds both finished in the two phases, d = mean ensemble of A - mean of B
    with the standard error of a difference of two independent means,
    sqrt(se_A^2 + se_B^2) (``_mean_se`` over seeds; a seed does not pair the two
    trainings: the variants draw different random streams). The verdict is that of
    rounds 17-18 (docs/learning.md): "A ahead" if d > 2 SE, "B ahead" if d < -2 SE,
    else "not shown"."""
    spec = PHASES[phase]
    phases = (spec["pools_with"], phase)
    out = [
        "| env | A | B | seeds | A per seed (mean) | B per seed (mean) | A / B "
        "| d = A - B +- SE | d / SE | verdict |",
        "|" + " --- |" * 10,
    ]

    def by_seed(env, variant):
        return {
            r["seed"]: r["ensemble"]
            for r in rows
            if r["phase"] in phases and r["env"] == f"{env}-v5" and r["preset"] == variant
        }

    for env in spec["envs"]:
        for a, b in spec.get("contrasts", ()):
            xa, xb = by_seed(env, a), by_seed(env, b)
            seeds = sorted(set(xa) & set(xb))
            if len(seeds) < 2:
                continue
            ma, mb, d, se, sign = _difference([xa[s] for s in seeds], [xb[s] for s in seeds])
            verdict = ("not shown", f"{a} ahead", f"{b} ahead")[sign]
            cells = [
                "/".join(map(str, seeds)),
                " / ".join(f"{xa[s]:.0f}" for s in seeds) + f" ({ma:.0f})",
                " / ".join(f"{xb[s]:.0f}" for s in seeds) + f" ({mb:.0f})",
                f"{ma / mb:.2f}x",
                f"{d:+.0f} +- {se:.0f}",
                f"{d / se:.1f}",
                verdict,
            ]
            out.append(f"| {env}-v5 | {a} | {b} | " + " | ".join(cells) + " |")
    return "\n".join(out) if len(out) > 2 else ""


def report(args) -> str:
    rows = load_rows(args.storage)
    os.makedirs(DOCS, exist_ok=True)
    with open(os.path.join(DOCS, "learning.json"), "w") as f:
        json.dump(rows, f, indent=1)
    cpus = collections.Counter(r.get("cpu") for r in rows)
    scored_on = ", ".join(
        f"{cpu} ({n} rows)" if cpu else f"unrecorded CPUs ({n} rows from before `cpu` was recorded)"
        for cpu, n in sorted(cpus.items(), key=lambda item: item[0] or "")
    )
    parts = [
        f"Report written on {platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}; final scores computed on {scored_on}. "
        "Final scores: each trial's last checkpoint, deterministic, one env copy, "
        "10 episodes per policy; mean +- std over seeds (the value alone for one seed).",
    ]
    for phase, spec in PHASES.items():
        if any(r["phase"] == phase for r in rows):
            parts += [
                "",
                f"## {phase}: {spec['steps']} env steps, seeds {list(spec['seeds'])}",
                "",
                table(rows, phase),
            ]
            paired = paired_table(rows, phase)
            if paired:
                parts += [
                    "",
                    "Per trial, episode by episode (every policy of a trial, and PPO of the "
                    "same seed, met the same 10 start states; +- one standard error over "
                    "episodes; the best member is the one with the highest mean on these "
                    "same episodes, so it is the max of K noisy scores; the held-out best "
                    "member is chosen on the even episodes and scored on the odd ones, and "
                    "the other way round, so no episode scores the member it chose):",
                    "",
                    paired,
                ]
            if spec.get("pools_with"):
                parts += [
                    "",
                    f"### {phase} pooled with {spec['pools_with']}: every seed of both",
                    "",
                    pooled_table(rows, phase),
                ]
                contrasts = contrast_table(rows, phase)
                if contrasts:
                    parts += [
                        "",
                        "Contrasts between ensemble variants over the seeds both finished "
                        "(rounds 17-18: the default against its K = 1; round 23: the default "
                        'with kl_window="last" against the default):',
                        "",
                        contrasts,
                    ]
            for n, rescored in sorted(load_rescored(phase).items()):
                parts += [
                    "",
                    f"### {phase}, rescored: {n} episodes per policy (`--rescore {n}`)",
                    "",
                    f"The same checkpoints and start states, {n} episodes of the Eq. 6 ensemble "
                    "and of every member (PPO: its policy); the first 10 are the ones above, "
                    "except on the trials rescored on another CPU model than their final "
                    "scores (`--rescore-anywhere`: a fresh draw of all N): "
                    f"{sum(not r.get('repeats_recorded', True) for r in rescored)} of the "
                    f"{len(rescored)} trials rescored.",
                    "",
                    table([scores_from_episodes(r) for r in rescored], phase),
                    "",
                    paired_table(rescored, phase),
                ]
                if spec.get("pools_with"):
                    other = load_rescored(spec["pools_with"]).get(n, [])
                    parts += [
                        "",
                        f"Pooled with {spec['pools_with']}'s `--rescore {n}` (the same "
                        "columns as the pooled table above, from these episodes):",
                        "",
                        pooled_table([scores_from_episodes(r) for r in other + rescored], phase),
                    ]
            for n, rescored in sorted(load_rescored(phase, explore=True).items()):
                parts += [
                    "",
                    f"### {phase}, sampled actions: {n} episodes per policy "
                    f"(`--rescore {n} --rescore-explore`)",
                    "",
                    "A diagnostic, not the study's scores: the same checkpoints and start "
                    f"states, {n} episodes of the Eq. 6 ensemble and of every member (PPO: its "
                    "policy), each sampling its actions as in training (a member with its own "
                    "std; the ensemble with Eq. 6's, sum sigma_k^2 / K^2).",
                    "",
                    table([scores_from_episodes(r) for r in rescored], phase),
                ]
    text = "\n".join(parts) + "\n"
    os.makedirs(args.storage, exist_ok=True)
    with open(os.path.join(args.storage, "tables.md"), "w") as f:
        f.write(text)
    write_tables(os.path.join(DOCS, "learning.md"), text)
    return text


def _long_snapshots():
    """``(phase, name, snapshot)`` of every committed experiment (``SNAPSHOT``) of a phase
    of at least ``CONFIRMATION_STEPS``, in phase and name order."""
    for phase, spec in PHASES.items():
        if spec["steps"] < CONFIRMATION_STEPS:
            continue
        for path in sorted(glob.glob(os.path.join(SNAPSHOT, phase, "*.json"))):
            with open(path) as f:
                yield phase, os.path.basename(path)[:-5], json.load(f)


def reached_table(threshold: float) -> str:
    """A diagnostic of the committed curves (``SNAPSHOT``; snapshot first): per env and
    variant, over every trial of a phase of at least ``CONFIRMATION_STEPS``, how many
    trials' training return (the stochastic ``train_return`` curve, not a final score)
    never reached ``threshold``, which ones, and the median env steps at which the
    others first did. Written for Walker2d's plateau (docs/learning.md, round 18): a run
    whose return stays below about 2100 and never learns to walk."""
    found = collections.defaultdict(list)
    for _, _, snap in _long_snapshots():
        r = snap["rows"][0]
        for curve in snap["curves"].values():
            pairs = [(s, x) for s, x in zip(curve["steps"], curve["train_return"]) if x is not None]
            first = next((s for s, x in pairs if x >= threshold), None)
            best = max(x for _, x in pairs)
            found[(r["env"], r["preset"])].append((r["seed"], first, best))
    out = [
        f"| env | variant | trials | never reached {threshold:.0f} (seed: max) "
        "| the others: median env steps to reach it |",
        "|" + " --- |" * 5,
    ]
    for (env, variant), trials in sorted(found.items()):
        never = [f"{seed}: {best:.0f}" for seed, first, best in sorted(trials) if first is None]
        reached = [first for _, first, _ in trials if first is not None]
        median = f"{statistics.median(reached) / 1000:.0f}k" if reached else "n/a"
        out.append(
            f"| {env} | {variant} | {len(trials)} | {len(never)}"
            + (f" ({', '.join(never)})" if never else "")
            + f" | {median} |"
        )
    return "\n".join(out)


def final_std_table() -> str:
    """A diagnostic of the committed final checkpoints (``_final_archive``): per env and
    variant of the >= ``CONFIRMATION_STEPS`` phases, each trial's exploration noise at
    the end, exp(log_std) averaged over the action dimensions and the members (PPO: its
    one state-independent log_std), beside its final score. Written for round 18
    (docs/learning.md): K = 1's exploration collapse."""
    import pickle
    import tarfile

    import numpy as np

    found = collections.defaultdict(list)
    for phase, name, snap in _long_snapshots():
        if not os.path.exists(_final_archive(phase, name)):
            continue
        r = snap["rows"][0]
        with tarfile.open(_final_archive(phase, name)) as tar:
            member = next(
                m for m in tar.getmembers() if m.name.endswith("default_policy/module_state.pkl")
            )
            state = pickle.load(tar.extractfile(member))
        log_std = np.asarray(state["log_std"] if "log_std" in state else state["pi.log_std"])
        score = r["policy"] if r["algo"] == "PPO" else r["ensemble"]
        found[(r["env"], r["preset"])].append((r["seed"], float(np.exp(log_std).mean()), score))
    out = [
        "| env | variant | trials | final std per seed (score) | mean std | min - max |",
        "|" + " --- |" * 6,
    ]
    for (env, variant), trials in sorted(found.items()):
        stds = [x for _, x, _ in trials]
        cells = " / ".join(f"{seed}: {x:.2f} ({score:.0f})" for seed, x, score in sorted(trials))
        out.append(
            f"| {env} | {variant} | {len(trials)} | {cells} | {sum(stds) / len(stds):.3f} "
            f"| {min(stds):.2f} - {max(stds):.2f} |"
        )
    return "\n".join(out)


def std_curve_table(every: int = 50) -> str:
    """A diagnostic of the committed curves (``SNAPSHOT``): per trial of the >=
    ``CONFIRMATION_STEPS`` phases that logged ``action_std`` (the learner's mean
    exp(log_std) over action dimensions and members, from round 19 on), the std at
    iterations 1, 1 + ``every``, ... and the last (every 100k env steps at
    ``every=50``). Written for rounds 19-20 (docs/learning.md): when one member's
    exploration noise falls."""
    rows = []
    for _, _, snap in _long_snapshots():
        r = snap["rows"][0]
        for curve in snap["curves"].values():
            stds = curve.get("action_std")
            if not stds or all(x is None for x in stds):
                continue
            picks = sorted({*range(0, len(stds), every), len(stds) - 1})
            rows.append(
                (
                    r["env"],
                    r["preset"],
                    r["seed"],
                    " / ".join("n/a" if stds[i] is None else f"{stds[i]:.3f}" for i in picks),
                    f"{curve['steps'][picks[-1]] / 1000:.0f}k",
                )
            )
    out = [
        f"| env | variant | seed | action_std at iterations 1, {1 + every}, ... and the last "
        "| last at |",
        "|" + " --- |" * 5,
    ]
    out += [
        f"| {env} | {v} | {seed} | {cells} | {last} |" for env, v, seed, cells, last in sorted(rows)
    ]
    return "\n".join(out)


TABLES_BEGIN, TABLES_END = "<!-- tables: benchmarks/learning.py --report -->", "<!-- /tables -->"


def write_tables(path: str, text: str) -> None:
    """Puts the tables between the markers of ``path`` (the analysis around them is
    written by hand); a file without the markers gets them appended."""
    block = f"{TABLES_BEGIN}\n{text}{TABLES_END}\n"
    old = open(path).read() if os.path.exists(path) else ""
    if TABLES_BEGIN in old and TABLES_END in old:
        head, rest = old.split(TABLES_BEGIN, 1)
        new = head + block + rest.split(TABLES_END, 1)[1].lstrip("\n")
    else:
        new = old + ("\n" if old else "") + block
    with open(path, "w") as f:
        f.write(new)


# `--plot`: the confirmation's curves of what the study compares (the four), from
# the committed snapshots, so a session whose storage holds only its own trials draws
# the same figure from every seed done so far.
PLOT_VARIANTS = {
    "depo-default-clipnet": "DEPO, DEPOConfig()",
    "depo-paper": "DEPO, DEPOConfig.paper() mechanisms",
    "ppo": "PPO",
    "ippo": "IPPO",
}


def _snapshot_results(curve: dict) -> list:
    """A committed curve (`_curve`) as RLlib result dicts, without its in-training
    evaluations: before 2026-12-18 those of filtered runs could run on an empty
    observation filter (docs/learning.md, protocol), so the figure draws training returns
    and the final scores stay in the tables."""
    results = []
    for i in range(len(curve["steps"])):
        r = {}
        for name, key in CURVE_KEYS.items():
            # Curves committed before a key was added lack it (e.g. return_scale).
            value = curve[name][i] if name in curve else None
            if name.startswith("eval_") or value is None:
                continue
            *parents, leaf = key.split("/")
            d = r
            for part in parents:
                d = d.setdefault(part, {})
            d[leaf] = value
        for member, values in curve["members"].items():
            if values[i] is not None:
                r.setdefault("env_runners", {})[f"{member}/episode_return_mean"] = values[i]
        results.append(r)
    return results


def plot(args) -> None:
    from rllib_depo.tools.plotting import Run, plot_runs, trial_from_results

    spec = PHASES["confirmation"]
    for env in spec["envs"]:
        runs = []
        for variant, label in PLOT_VARIANTS.items():
            algo, settings = VARIANTS[variant]
            trials = []
            for seed in spec["seeds"]:
                name = experiment_name(env, variant, seed)
                path = os.path.join(SNAPSHOT, "confirmation", name + ".json")
                if not os.path.exists(path):
                    continue
                with open(path) as f:
                    curves = json.load(f)["curves"]
                for curve in curves.values():
                    params = {**settings, "seed": seed}
                    results = _snapshot_results(curve)
                    trials.append(trial_from_results(path, path, results, params, algo))
            if trials:
                runs.append(Run(label, algo, variant, trials))
        if runs:
            plot_runs(
                runs,
                os.path.join(DOCS, f"learning_{env.lower()}.png"),
                title=f"{env}-v5, {spec['steps']} env steps, seeds {list(spec['seeds'])}; "
                "training returns (stochastic), final deterministic scores in docs/learning.md",
            )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--phase", choices=sorted(PHASES), default="screening")
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        help="experiments run at once, one process each (default 2)",
    )
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument(
        "--status", action="store_true", help="print which experiments are done and stop"
    )
    p.add_argument(
        "--report",
        action="store_true",
        help="write docs/learning.json and the tables; train nothing",
    )
    p.add_argument(
        "--add-episode-returns",
        action="store_true",
        help=f"rescore finished experiments' rows that lack {EPISODES} (or {EXECUTED}) and "
        "fill them in (stops if a rescored mean differs from the recorded one)",
    )
    p.add_argument(
        "--rescore",
        type=int,
        metavar="N",
        help="score the finished experiments' checkpoints again, N episodes per policy "
        f"(the ensemble and every member; PPO's policy), into {SNAPSHOT}/PHASE/rescored_N "
        "(with --workers: that many at once); trains nothing",
    )
    p.add_argument(
        "--rescore-anywhere",
        action="store_true",
        help="with --rescore: where a trial was scored on another (or an unrecorded) CPU "
        "model, keep its N episodes as a fresh draw instead of stopping because the first "
        "ones do not repeat the recorded ones (still stops on the scoring CPU model)",
    )
    p.add_argument(
        "--rescore-explore",
        action="store_true",
        help="with --rescore: sample actions as in training instead of acting "
        f"deterministically, into {SNAPSHOT}/PHASE/rescored_explore_N (a diagnostic; "
        "the deterministic scores stay the study's)",
    )
    p.add_argument(
        "--snapshot",
        action="store_true",
        help=f"copy finished experiments' scores and curves into {SNAPSHOT}, and archive "
        "stopped unfinished ones (newest checkpoints) for the next session (to commit); "
        "one a live worker still trains is not archived",
    )
    p.add_argument(
        "--reached",
        type=float,
        metavar="R",
        help="print, per env and variant of the >= 1M-step phases, the committed trials "
        "whose training return never reached R; train nothing",
    )
    p.add_argument(
        "--final-std",
        action="store_true",
        help="print, per env and variant of the >= 1M-step phases, each committed final "
        "checkpoint's exploration noise (mean exp(log_std)) beside its score; train nothing",
    )
    p.add_argument(
        "--std-curve",
        action="store_true",
        help="print, per trial of the >= 1M-step phases that logged action_std, the "
        "exploration noise every 50 iterations of training; train nothing",
    )
    p.add_argument(
        "--plot", action="store_true", help="with --report: also draw docs/learning_{env}.png"
    )
    p.add_argument(
        "--checkpoint-freq", type=int, default=25, help="checkpoint every N iterations (default 25)"
    )
    p.add_argument(
        "--final-episodes",
        type=int,
        default=10,
        help="episodes per policy in the final scores (default 10)",
    )
    p.add_argument(
        "--storage", default=DEFAULT_STORAGE, help=f"results folder (default {DEFAULT_STORAGE})"
    )
    p.add_argument(
        "--variants",
        nargs="+",
        metavar="VARIANT",
        help="run only these of the phase's variants (in the phase's order); default all",
    )
    p.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        metavar="SEED",
        help="in a per-seed phase (confirmation, long): run or --rescore only these of its "
        "seeds; default all",
    )
    args = p.parse_args(argv)
    if args.rescore is not None and args.rescore < 2:
        p.error(
            f"--rescore {args.rescore}: need at least 2 episodes per policy (a standard error)."
        )
    for flag in ("rescore_anywhere", "rescore_explore"):
        if getattr(args, flag) and args.rescore is None:
            p.error(f"--{flag.replace('_', '-')} only applies with --rescore N.")
    unknown = sorted(set(args.variants or ()) - set(PHASES[args.phase]["variants"]))
    if unknown:
        p.error(
            f"--variants {unknown} are not in phase {args.phase!r}: it has "
            f"{list(PHASES[args.phase]['variants'])}"
        )
    if args.seeds:
        spec = PHASES[args.phase]
        if not spec.get("per_seed"):
            p.error(
                f"--seeds applies to a per-seed phase ({[n for n, x in PHASES.items() if x.get('per_seed')]}); "
                f"phase {args.phase!r} trains its seeds {list(spec['seeds'])} in one experiment per variant"
            )
        bad = sorted(set(args.seeds) - set(spec["seeds"]))
        if bad:
            p.error(f"--seeds {bad} are not in phase {args.phase!r}: it has {list(spec['seeds'])}")
    if args.status:
        print(status(args))
        return 0
    if args.add_episode_returns:
        print(f"{add_episode_returns(args)} trials rescored")
        return 0
    if args.snapshot:
        print(f"{snapshot(args)} experiments written to {SNAPSHOT}")
        print(f"{archive_unfinished(args)} unfinished experiments archived (to continue)")
        return 0
    if args.final_std:
        print(final_std_table())
        return 0
    if args.std_curve:
        print(std_curve_table())
        return 0
    if args.reached is not None:
        print(reached_table(args.reached))
        return 0
    if args.report:
        print(report(args))
        if args.plot:
            plot(args)
        return 0
    if args.worker and args.rescore:
        import torch

        torch.set_num_threads(1)  # as the final scores ran (see worker)
        print(f"{rescore(args)} experiments rescored", flush=True)
        return 0
    if args.worker:
        return worker(args)
    return run_workers(args)


if __name__ == "__main__":
    sys.exit(main())
