"""The learner's arithmetic alone: one DEPO minibatch step against one PPO minibatch step.

Needs torch only (no Ray, gymnasium or MuJoCo), so it runs on a bare GPU image:
DEPO's ensemble networks (`EnsembleMLP`), its two backward passes (task and
diversity gradients), Eq. 20 fusion per member, per-member clipping and fused Adam,
against PPO's single actor and critic (one backward pass, global clip, Adam), on
random Hopper-shaped data (11 observations, 3 actions). Each variant is timed
interleaved with the others, medians of ``--repeats`` rounds of ``--steps`` steps.

    python benchmarks/learner_core.py                        # CPU, fp32 and bf16
    python benchmarks/learner_core.py --device cuda          # a GPU
    python benchmarks/learner_core.py --compile              # also DEPO with torch.compile'd networks
    python benchmarks/learner_core.py --against 7096222      # A/B: this tree's networks against a revision's

``--against REV`` is an A/B of the ensemble networks (`rllib_depo/torch/ensemble_mlp.py`)
at git revision REV against this tree's, inside the same DEPO step (the rest of the
step is this tree's), in each precision; it also times a second, separate copy of
REV's step, an A/A control whose ratio shows the machine's noise floor. A difference
smaller than the A/A's distance from 1.00 is not shown by the run.

``--compile`` adds DEPO with each ensemble network wrapped in ``torch.compile``
(inductor: the bias adds and activations, forward and backward, fused into generated
kernels around the matmuls; the same maths, rounding may differ in the last bits),
to show what fusing the elementwise work would save. Compilation happens in the
warm-up round.

RLlib's per-minibatch overhead (connector, batching, metrics) is not in these
figures; `benchmarks/throughput.py` measures the whole learner.
"""

import argparse
import importlib.util
import os
import random
import statistics
import subprocess
import tempfile
import time

import torch

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "rllib_depo")


def _load(name, relpath, path=None):
    """A torch-only module of the package, loaded by path (``path``: another copy of
    it): importing `rllib_depo` itself would import Ray, which a bare GPU image lacks."""
    spec = importlib.util.spec_from_file_location(name, path or os.path.join(PACKAGE, relpath))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


objectives = _load("depo_objectives", "objectives.py")
MLP_PATH = os.path.join("torch", "ensemble_mlp.py")
EnsembleMLP = _load("depo_ensemble_mlp", MLP_PATH).EnsembleMLP


def ensemble_mlp_at(revision):
    """`EnsembleMLP` as it is at git revision ``revision`` (read with ``git show``)."""
    root = os.path.dirname(PACKAGE)
    try:
        source = subprocess.run(
            ["git", "show", f"{revision}:rllib_depo/{MLP_PATH}"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        detail = getattr(error, "stderr", "") or error
        raise SystemExit(
            f"--against {revision!r}: cannot read rllib_depo/{MLP_PATH} at that revision "
            f"({str(detail).strip()}); give a commit of this repository that has the file "
            "(e.g. `git log --oneline -- rllib_depo/torch/ensemble_mlp.py`)"
        ) from None
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(source)
    try:
        return _load(f"depo_ensemble_mlp_{revision}", MLP_PATH, f.name).EnsembleMLP
    finally:
        os.unlink(f.name)


def make_step(
    k, hidden, obs_dim, act_dim, batch, device, precision, depo, compiled=False, mlp=None
):
    """One minibatch update as a closure; ``depo=False`` is PPO (K=1, one pass);
    ``compiled``: the networks run through ``torch.compile``; ``mlp``: the ensemble
    network class (default: this tree's `EnsembleMLP`)."""
    k = k if depo else 1
    mlp = mlp or EnsembleMLP
    actor = mlp(k, obs_dim, [hidden, hidden], act_dim, "relu").to(device)
    critic = mlp(k, obs_dim, [hidden, hidden], 1, "relu").to(device)
    dvn = mlp(k, obs_dim, [hidden, hidden], 1, "relu").to(device) if depo else None
    # Compiled callables share the modules' parameters; the optimizer sees the same tensors.
    run_actor, run_critic, run_dvn = (
        (torch.compile(m, dynamic=False) if compiled and m is not None else m)
        for m in (actor, critic, dvn)
    )
    log_std = torch.zeros(k, act_dim, device=device, requires_grad=True)
    actor_params = list(actor.parameters()) + [log_std]
    other_params = list(critic.parameters()) + (list(dvn.parameters()) if depo else [])
    opt = torch.optim.Adam(
        actor_params + other_params, lr=1e-4, fused=device.type in ("cuda", "cpu")
    )
    obs = torch.randn(batch, obs_dim, device=device)
    actions = torch.randn(batch, act_dim, device=device)
    old_logp = torch.randn(batch, device=device) - 3.0
    adv = torch.randn(batch, device=device)
    div_adv = torch.randn(k, batch, device=device)
    targets = torch.randn(batch, device=device)
    own = torch.arange(batch, device=device) % k
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

    def step():
        with autocast:
            means = run_actor(obs).float()
            values = run_critic(obs).float().squeeze(-1)
            dvn_values = run_dvn(obs).float().squeeze(-1) if depo else None
        logp = objectives.gaussian_log_prob(actions[None], means, log_std[:, None, :])
        ratio = torch.exp((logp - old_logp[None]).clamp(max=20.0))
        if depo:
            task = -objectives.two_side_clip(ratio, adv[None], 0.2).mean(-1)
            div = -objectives.two_side_clip(ratio, div_adv, 0.2).mean(-1)
            # Critic k on its own rows (one in K), DVN k on all rows.
            vf = (
                (values - targets[None]).pow(2)
                * (own[None] == torch.arange(k, device=device)[:, None])
            ).mean(-1)
            total = (task + vf + (dvn_values - targets[None]).pow(2).mean(-1)).sum()
            g_d = torch.autograd.grad(div.sum(), actor_params, retain_graph=True)
            g_all = torch.autograd.grad(total, actor_params + other_params)
            flat_t = torch.cat([g.reshape(k, -1) for g in g_all[: len(actor_params)]], 1)
            flat_d = torch.cat([g.reshape(k, -1) for g in g_d], 1)
            flat_o = torch.cat([g.reshape(k, -1) for g in g_all[len(actor_params) :]], 1)
            fused = objectives.fuse_gradients(flat_t, flat_d)  # Eq. 20 per member
            norms = torch.sqrt(fused.pow(2).sum(1) + flat_o.pow(2).sum(1))
            scale = torch.clamp(10.0 / (norms + 1e-6), max=1.0)[:, None]
            for flat, params in ((fused * scale, actor_params), (flat_o * scale, other_params)):
                offset = 0
                for p in params:
                    n = p[0].numel()
                    p.grad = flat[:, offset : offset + n].reshape(p.shape).contiguous()
                    offset += n
        else:
            surrogate = objectives.ppo_clip(ratio, adv[None], 0.2).mean()
            loss = -surrogate + (values - targets[None]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(actor_params + other_params, 10.0)
        opt.step()

    return step


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--k", type=int, default=5)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=1024, help="minibatch rows (paper: 1024)")
    p.add_argument("--steps", type=int, default=20, help="minibatch steps per timed round")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--compile", action="store_true", help="also DEPO with torch.compile'd networks")
    p.add_argument(
        "--against",
        metavar="REV",
        help="A/B: DEPO with the ensemble networks of git revision REV against this "
        "tree's, plus an A/A control (a second copy of REV's step)",
    )
    args = p.parse_args(argv)
    device = torch.device(args.device)
    variants = {"PPO fp32": ("fp32", False, False, None)}
    if args.against:
        old = ensemble_mlp_at(args.against)
        for prec in ("fp32", "bf16"):
            variants[f"DEPO {prec} {args.against}"] = (prec, True, False, old)
            variants[f"DEPO {prec} {args.against} A/A"] = (prec, True, False, old)
            variants[f"DEPO {prec} this tree"] = (prec, True, False, None)
    else:
        variants["DEPO fp32"] = ("fp32", True, False, None)
        variants["DEPO bf16"] = ("bf16", True, False, None)
    if args.compile:
        variants["DEPO fp32 compiled"] = ("fp32", True, True, None)
        variants["DEPO bf16 compiled"] = ("bf16", True, True, None)
    steps = {}
    for n, (prec, depo, compiled, mlp) in variants.items():
        torch.manual_seed(0)  # the same initial weights and data for every variant
        steps[n] = make_step(
            args.k, args.hidden, 11, 3, args.batch, device, prec, depo, compiled, mlp
        )
    times = {n: [] for n in variants}
    order = random.Random(0)
    for _ in range(args.repeats + 1):  # the first round warms up
        names = list(steps)
        order.shuffle(names)  # no variant always runs first (or after the same one)
        for name in names:
            step = steps[name]
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            for _ in range(args.steps):
                step()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[name].append((time.perf_counter() - start) / args.steps)
    name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"CPU ({os.cpu_count()} logical cores)"
    )
    print(
        f"{name}, torch {torch.__version__}: K={args.k}, {args.hidden}x{args.hidden}, minibatch {args.batch}"
    )
    median = {n: statistics.median(t[1:]) for n, t in times.items()}
    width = max(len(n) for n in median)
    for n, m in median.items():
        print(
            f"{n:{width}s} {m * 1e3:8.2f} ms / minibatch   {m / median['PPO fp32']:5.2f}x PPO fp32"
        )
    if args.against:
        for prec in ("fp32", "bf16"):
            old = median[f"DEPO {prec} {args.against}"]
            print(
                f"DEPO {prec}: this tree / {args.against} {median[f'DEPO {prec} this tree'] / old:.3f}"
                f"   A/A (noise floor) {median[f'DEPO {prec} {args.against} A/A'] / old:.3f}"
            )


if __name__ == "__main__":
    main()
