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
import statistics
import time

import torch

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "rllib_depo")


def _load(name, relpath):
    """A torch-only module of the package, loaded by path: importing `rllib_depo` itself
    would import Ray, which a bare GPU image lacks."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(PACKAGE, relpath))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


objectives = _load("depo_objectives", "objectives.py")
EnsembleMLP = _load("depo_ensemble_mlp", os.path.join("torch", "ensemble_mlp.py")).EnsembleMLP


def make_step(k, hidden, obs_dim, act_dim, batch, device, precision, depo, compiled=False):
    """One minibatch update as a closure; ``depo=False`` is PPO (K=1, one pass);
    ``compiled``: the networks run through ``torch.compile``."""
    k = k if depo else 1
    actor = EnsembleMLP(k, obs_dim, [hidden, hidden], act_dim, "relu").to(device)
    critic = EnsembleMLP(k, obs_dim, [hidden, hidden], 1, "relu").to(device)
    dvn = EnsembleMLP(k, obs_dim, [hidden, hidden], 1, "relu").to(device) if depo else None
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
    args = p.parse_args(argv)
    device = torch.device(args.device)
    variants = {
        "PPO fp32": ("fp32", False, False),
        "DEPO fp32": ("fp32", True, False),
        "DEPO bf16": ("bf16", True, False),
    }
    if args.compile:
        variants["DEPO fp32 compiled"] = ("fp32", True, True)
        variants["DEPO bf16 compiled"] = ("bf16", True, True)
    steps = {
        n: make_step(args.k, args.hidden, 11, 3, args.batch, device, prec, depo, compiled)
        for n, (prec, depo, compiled) in variants.items()
    }
    times = {n: [] for n in variants}
    for _ in range(args.repeats + 1):  # the first round warms up
        for name, step in steps.items():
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
    ppo = statistics.median(times["PPO fp32"][1:])
    for n, t in times.items():
        m = statistics.median(t[1:])
        print(f"{n:18s} {m * 1e3:8.2f} ms / minibatch   {m / ppo:5.2f}x PPO fp32")


if __name__ == "__main__":
    main()
