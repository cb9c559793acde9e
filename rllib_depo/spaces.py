"""The spaces DEPO works with: probing an env as env runners make it, and checking them.

DEPO acts in one single-agent task with a flat Box observation (after the user's
env-to-module connectors) and a 1-D Box action space (Eq. 19 measures distances
between Gaussian action means). Every check raises a ValueError that names the
space and the fix, before any actor starts.
"""

import gymnasium as gym
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.env.env_context import EnvContext


def check_spaces(observation_space: gym.Space, action_space: gym.Space) -> None:
    """Raises a ValueError naming the space if DEPO cannot handle it."""
    if action_space is None:
        raise ValueError(
            "DEPO found no action space: the env is probably multi-agent (its spaces are per "
            "agent). DEPO trains single-agent tasks only; use RLlib's PPO for multi-agent envs."
        )
    if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(
            f"DEPO needs a 1-D continuous (Box) action space; got {action_space}. "
            "Its diversity reward (Eq. 19) is the distance between Gaussian action "
            "means, which a discrete or nested action space does not have. Use a "
            "continuous-control env (e.g. Hopper-v5) or RLlib's PPO."
        )
    if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 1:
        raise ValueError(
            f"DEPO's MLP members need a flat 1-D Box observation space; got "
            f"{observation_space}. Flatten the observations with RLlib's connector "
            "(`.env_runners(env_to_module_connector=lambda env, spaces, device: "
            "FlattenObservations())`, from ray.rllib.connectors.env_to_module) or a "
            "gymnasium wrapper (gymnasium.wrappers.FlattenObservation)."
        )


def probe_env_spaces(config: AlgorithmConfig):
    """The (observation, action) spaces of one env copy, made the way env runners make it.

    Raises a ValueError naming the env when it cannot be created.
    """
    if config.observation_space is not None and config.action_space is not None:
        return config.observation_space, config.action_space
    from ray.tune.registry import ENV_CREATOR, _global_registry

    env_spec = config.env
    ctx = EnvContext(config.env_config or {}, worker_index=0)
    try:
        if isinstance(env_spec, str) and _global_registry.contains(ENV_CREATOR, env_spec):
            env = _global_registry.get(ENV_CREATOR, env_spec)(ctx)
        elif callable(env_spec):
            env = env_spec(ctx)
        elif isinstance(env_spec, str):
            env = gym.make(env_spec, **(config.env_config or {}))
        else:
            raise ValueError(
                "no environment is set; call `.environment('Hopper-v5')` (a gymnasium id, "
                "an id registered with ray.tune.register_env, or an env class)."
            )
    except (gym.error.Error, ValueError, TypeError, ImportError, ModuleNotFoundError) as e:
        raise ValueError(
            f"DEPO cannot create env {env_spec!r}: {e}. Use a registered gymnasium id "
            "(e.g. 'Hopper-v5'; MuJoCo tasks need `pip install \"gymnasium[mujoco]\"`) or "
            "register it with ray.tune.register_env."
        ) from e
    try:
        from ray.rllib.env.multi_agent_env import MultiAgentEnv

        if isinstance(getattr(env, "unwrapped", env), MultiAgentEnv) or isinstance(
            env, MultiAgentEnv
        ):
            raise ValueError(_multi_agent_message(env_spec))
        return env.observation_space, env.action_space
    finally:
        env.close()


def _multi_agent_message(env_spec) -> str:
    return (
        f"env {env_spec!r} is a multi-agent env: DEPO trains an ensemble of K policies for one "
        "single-agent task (each member acting alone in its own env copies) and does not "
        "support multi-agent envs or `.multi_agent(...)` setups. Use RLlib's PPO for "
        "multi-agent training, or give DEPO a single-agent gymnasium.Env view of the task "
        "(one agent acting, the others scripted or frozen)."
    )


def probe_module_spaces(config: AlgorithmConfig):
    """The (observation, action) spaces DEPO's module sees: the env's, after the
    configured env-to-module connector pieces (e.g. RLlib's ``FlattenObservations``
    turns a Dict observation into a flat Box).

    Raises a ValueError naming the env when it cannot be created or is multi-agent.
    """
    if config.is_multi_agent:
        raise ValueError(_multi_agent_message(config.env))
    obs_space, act_space = probe_env_spaces(config)
    from ray.rllib.env import INPUT_ENV_SINGLE_SPACES, INPUT_ENV_SPACES

    spaces = {
        INPUT_ENV_SINGLE_SPACES: (obs_space, act_space),
        INPUT_ENV_SPACES: (obs_space, act_space),
    }
    pipeline = config.build_env_to_module_connector(spaces=spaces)
    return pipeline.observation_space, act_space
