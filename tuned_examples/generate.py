"""Writes the MuJoCo tuned examples (one place for the numbers).

    python tuned_examples/generate.py      # rewrites tuned_examples/{env}-{depo,ppo,ippo}[-paper].yaml

Two sets per env, DEPO, PPO and IPPO matched within each set:

- ``{env}-{depo,ppo,ippo}.yaml``: DEPO's defaults (`DEPOConfig()`: the learning
  study's settings, README "Results") at the study's 1M-step budget, on 2 CPUs;
  PPO and IPPO with the same hyper-parameters, networks and observation filter.
- ``{env}-{depo,ppo,ippo}-paper.yaml``: the paper's Tables 6 and 7 (`DEPOConfig.paper()`
  with Table 6's column for the env) at its 5e7-step budget, 10 env runners.

Edit the tables here or the package's defaults, not the YAML files.
"""

import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))

# Table 6 (environment-related; selected for PPO, shared by DEPO) and Table 1
# (returns at 5e7 steps on -v3 tasks: DEPO average / DEPO elite / PPO).
ENVS = {
    "Hopper": dict(lr=1e-4, lambda_=1.0, epochs=20, table1=(3608.0, 2922.8, 2860.1)),
    "Walker2d": dict(lr=2e-4, lambda_=1.0, epochs=20, table1=(6379.4, 6179.1, 3209.8)),
    "HalfCheetah": dict(lr=3e-4, lambda_=0.95, epochs=30, table1=(8022.8, 7529.5, 3559.4)),
    "Ant": dict(lr=1e-4, lambda_=0.95, epochs=20, table1=(6107.2, 5487.6, 4155.4)),
    "Humanoid": dict(lr=1e-4, lambda_=0.95, epochs=20, table1=(5276.0, 4114.0, 663.4)),
}

# Table 7 (environment-agnostic) as config keys. 10 env runners x 5 env copies
# (one per member) x 200 steps = the 10,000-step train batch. Evaluation runs one env
# copy per runner: RLlib keeps the first N episodes that finish, which with several
# copies favours short episodes.
PAPER_COMMON = """\
    num_env_runners: 10
    num_envs_per_env_runner: 5
    rollout_fragment_length: 200
    train_batch_size: 10000
    minibatch_size: 1024
    num_epochs: {epochs}
    lr: {lr}
    lambda: {lambda_}
    gamma: 0.99
    kl_coeff: 1.0
    kl_target: 0.01
    grad_clip: 10.0
    vf_clip_param: .inf
    evaluation_interval: 20
    evaluation_duration: 5
    evaluation_num_env_runners: 1
    evaluation_config: {{explore: false, num_envs_per_env_runner: 1}}
"""

PAPER_DEPO = """\
    num_policies: 5
    use_diversity: true
    tau: 0.005
    use_dvn: true
    use_delayed_update: true
    use_two_side_clip: true
    kl_reference: behaviour
    kl_adaptation: penalty
    kl_target_schedule: null
    bounded_diversity: false
    grad_clip_scope: member
    critic_on_shared_batch: false
    observation_filter: NoFilter
    # Table 7 says "Use Normalized Advantage: False", but Table 4 shows that
    # removing normalisation drops Walker2d from 6179 to 1105; docs/design.md §1 keeps it.
    normalize_advantages: true
    model_config: {fcnet_hiddens: [256, 256], fcnet_activation: relu}
"""

PAPER_IPPO = """\
    num_policies: 5
    observation_filter: NoFilter
    model_config: {fcnet_hiddens: [256, 256], fcnet_activation: relu}
"""

# PPO with one DEPO member's network: state-independent log-std, separate critic.
PAPER_PPO = """\
    model_config: {fcnet_hiddens: [256, 256], fcnet_activation: relu, free_log_std: true, vf_share_layers: false}
"""

HEADER = {
    "depo": "DEPO (K=5) on {env}-v5 with the paper's Tables 6 and 7 settings and its 5e7-step budget.\n"
    "# Paper (Table 1, {env}-v3, 5e7 steps): DEPO average {avg}, DEPO elite {elite}, PPO {ppo}.",
    "ppo": "RLlib's PPO on {env}-v5 with the networks and hyper-parameters of {lower}-depo-paper.yaml\n"
    "# (Table 6 was tuned for PPO). Paper (Table 1, {env}-v3, 5e7 steps): PPO {ppo}.",
    "ippo": "IPPO: 5 PPO policies trained independently on {env}-v5 (no sharing, no diversity,\n"
    "# PPO clip), settings of {lower}-depo-paper.yaml. Fig. 1's baseline: the paper reports that\n"
    "# such policies score lower as a uniform mixture than alone (no Table 1 entry).",
}

RUNS = {"depo": "DEPO", "ppo": "PPO", "ippo": "IPPO"}
# The study's budget for the default files (README "Results").
DEFAULT_STEPS = 1_000_000


def _yaml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and math.isinf(value):
        return ".inf"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_yaml_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def default_config_lines(kind: str) -> str:
    """DEPO's defaults (the package's `DEFAULT_TRAINING`) as config keys, for DEPO, PPO
    or IPPO: PPO and IPPO take the shared hyper-parameters, network and filter."""
    from rllib_depo.baselines import PPO_SETTINGS
    from rllib_depo.depo import DEFAULT_MODEL, DEFAULT_OBSERVATION_FILTER, DEFAULT_TRAINING

    # Two CPUs per trial: sampling in the trial's own process, one evaluation runner
    # (RLlib passes MeanStdFilter statistics to remote evaluation runners only).
    lines = ["    num_env_runners: 0", f"    observation_filter: {DEFAULT_OBSERVATION_FILTER}"]
    for key, value in DEFAULT_TRAINING.items():
        if kind == "depo" or key in PPO_SETTINGS or (kind == "ippo" and key == "num_policies"):
            lines.append(f"    {'lambda' if key == 'lambda_' else key}: {_yaml_value(value)}")
    model = dict(DEFAULT_MODEL)
    if kind == "ppo":
        model.update(free_log_std=True, vf_share_layers=False)
    lines += [
        "    evaluation_interval: 50",
        "    evaluation_duration: 5",
        "    evaluation_num_env_runners: 1",
        f"    model_config: {_yaml_value(model)}",
    ]
    return "\n".join(lines) + "\n"


def write_default(env, kind, out_dir=HERE):
    lower = env.lower()
    what = {
        "depo": f"DEPO (K=5) on {env}-v5 with DEPO's defaults (DEPOConfig(): the learning study's settings)",
        "ppo": f"RLlib's PPO on {env}-v5 with the hyper-parameters, network and observation filter of {lower}-depo.yaml",
        "ippo": f"IPPO (5 PPO policies trained independently) on {env}-v5 with the settings of {lower}-depo.yaml",
    }[kind]
    text = (
        f"# {what}.\n"
        '# Budget: 1M env steps, the learning study\'s confirmation budget (README "Results").\n'
        f"# Run: rllib-depo train file tuned_examples/{lower}-{kind}.yaml\n"
        "# Generated by tuned_examples/generate.py from the package's defaults; edit those.\n"
        f"{lower}-{kind}:\n"
        f"  env: {env}-v5\n"
        f"  run: {RUNS[kind]}\n"
        "  stop:\n"
        f"    num_env_steps_sampled_lifetime: {DEFAULT_STEPS}\n"
        "  config:\n" + default_config_lines(kind)
    )
    with open(os.path.join(out_dir, f"{lower}-{kind}.yaml"), "w") as f:
        f.write(text)


def write_paper(env, kind, p, out_dir=HERE):
    lower = env.lower()
    avg, elite, ppo = p["table1"]
    extra = {"depo": PAPER_DEPO, "ppo": PAPER_PPO, "ippo": PAPER_IPPO}[kind]
    text = (
        f"# {HEADER[kind].format(env=env, lower=lower, avg=avg, elite=elite, ppo=ppo)}\n"
        "# Budget: 5e7 env steps, as in the paper. -v5 tasks (gymnasium + mujoco) instead of\n"
        "# the paper's -v3 (mujoco-py).\n"
        f"# Run: rllib-depo train file tuned_examples/{lower}-{kind}-paper.yaml\n"
        "# Generated by tuned_examples/generate.py from Tables 6 and 7; edit that file.\n"
        f"{lower}-{kind}-paper:\n"
        f"  env: {env}-v5\n"
        f"  run: {RUNS[kind]}\n"
        "  stop:\n"
        "    num_env_steps_sampled_lifetime: 50000000\n"
        "  config:\n" + PAPER_COMMON.format(**p) + extra
    )
    with open(os.path.join(out_dir, f"{lower}-{kind}-paper.yaml"), "w") as f:
        f.write(text)


def write_all(out_dir=HERE):
    for env, params in ENVS.items():
        for kind in RUNS:
            write_paper(env, kind, params, out_dir)
            write_default(env, kind, out_dir)


if __name__ == "__main__":
    write_all()
