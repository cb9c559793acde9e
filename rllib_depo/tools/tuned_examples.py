"""RLlib-style YAML tuned examples: load, check every key, and run them through Tune.

The format is the one RLlib's removed ``rllib train file`` command read::

    hopper-depo:                 # experiment name (Tune's folder name)
        env: Hopper-v5           # gymnasium id or an id registered with ray.tune.register_env
        run: DEPO                # any registered trainable: DEPO, IPPO, PPO, SAC, ...
        stop:                    # Tune stopping criteria; nested keys as a/b or as a mapping
            num_env_steps_sampled_lifetime: 50000000
        config:                  # keys of the algorithm's config (``AlgorithmConfig.to_dict()``)
            num_policies: 5
            lr: 0.0001
            model_config: {fcnet_hiddens: [256, 256]}

RLlib's ``update_from_dict`` accepts any key silently, so a typo would train with
the default instead. Here an unknown config or stop key is an error naming the
key, the file and the nearest valid key, raised before Ray starts.
"""

import importlib
import json
import os
import re
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import yaml

from rllib_depo.config_keys import did_you_mean, to_attribute_names, unknown_key_message
from rllib_depo.tools.errors import UserInputError

# Top-level keys of one experiment in a tuned-example file.
EXPERIMENT_KEYS = ("env", "run", "stop", "config")

# Stopping criteria: Tune compares result[key] >= value after flattening with "/".
# Scalars at the top of every RLlib result, then nested families (k = member index).
_TOP_LEVEL_STOP_KEYS = (
    "training_iteration",
    "time_total_s",
    "time_this_iter_s",
    "time_since_restore",
    "iterations_since_restore",
    "num_env_steps_sampled_lifetime",
    "num_training_step_calls_per_iteration",
)
_RETURN_STATS = (
    "episode_return_mean",
    "episode_return_max",
    "episode_return_min",
    "episode_len_mean",
    "episode_len_max",
    "episode_len_min",
)
_ENV_RUNNER_STATS = _RETURN_STATS + (
    "num_episodes",
    "num_episodes_lifetime",
    "num_env_steps_sampled",
    "num_env_steps_sampled_lifetime",
)
_EVAL_GROUPS = ("env_runners", "ensemble", "median", "elite", "voting")
_STOP_KEY_PATTERNS = (
    re.compile(r"env_runners/(%s)" % "|".join(_ENV_RUNNER_STATS)),
    re.compile(r"env_runners/member_\d+/(episode_return_mean|num_env_steps_sampled)"),
    re.compile(
        r"evaluation/(%s|member_\d+)/(%s)" % ("|".join(_EVAL_GROUPS), "|".join(_RETURN_STATS))
    ),
    re.compile(r"learners/[^/]+/[A-Za-z0-9_]+"),
    re.compile(r"learners/[^/]+/member_\d+/[A-Za-z0-9_]+"),
)


def _example_stop_keys() -> List[str]:
    """Concrete stop keys (member 0 standing for every k) for "did you mean" hints."""
    keys = list(_TOP_LEVEL_STOP_KEYS)
    keys += [f"env_runners/{s}" for s in _ENV_RUNNER_STATS]
    keys += [
        "env_runners/member_0/episode_return_mean",
        "env_runners/member_0/num_env_steps_sampled",
    ]
    keys += [f"evaluation/{g}/{s}" for g in _EVAL_GROUPS + ("member_0",) for s in _RETURN_STATS]
    keys += [
        "learners/default_policy/diversity_reward_mean",
        "learners/default_policy/objective_similarity",
        "learners/__all_modules__/num_env_steps_trained_lifetime",
    ]
    return keys


@dataclass
class Experiment:
    """One ``name: {env, run, stop, config}`` entry, checked and ready for Tune."""

    name: str
    run: str
    env: Any
    stop: Dict[str, Any]
    config: Dict[str, Any]
    source: str = "<dict>"
    trainable: Any = field(default=None, repr=False)
    num_samples: int = 1  # Tune's num_samples (seeds are a grid, see `seeded_trials`)


# ---- loading ------------------------------------------------------------------


def load_experiments(path: str) -> Dict[str, Dict[str, Any]]:
    """Parse a tuned-example YAML file into ``{name: {env, run, stop, config}}``."""
    if not os.path.exists(path):
        raise UserInputError(
            f"tuned-example file {path!r} does not exist. Give the path of a YAML file, e.g. tuned_examples/inverted-pendulum-depo.yaml."
        )
    if os.path.isdir(path):
        raise UserInputError(
            f"{path!r} is a directory; give one YAML file (e.g. {os.path.join(path, 'hopper-depo.yaml')})."
        )
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise UserInputError(f"{path} is not valid YAML: {problem}{where}.") from None
    if not isinstance(data, dict) or not data:
        raise UserInputError(
            f"{path} must map experiment names to {{env, run, stop, config}} (RLlib's tuned-example "
            f"format), e.g.\n  my-run:\n    env: Hopper-v5\n    run: DEPO\n    stop: {{training_iteration: 10}}\n    config: {{}}\ngot {type(data).__name__}."
        )
    for name, spec in data.items():
        if not isinstance(spec, dict):
            raise UserInputError(
                f"{path}: experiment {name!r} must be a mapping with keys {EXPERIMENT_KEYS}; got {spec!r}."
            )
        for key in spec:
            if key not in EXPERIMENT_KEYS:
                raise UserInputError(
                    f"{path}: experiment {name!r} has unknown key {key!r}; an experiment has keys "
                    f"{EXPERIMENT_KEYS}.{did_you_mean(str(key), EXPERIMENT_KEYS)}"
                )
        if "run" not in spec:
            raise UserInputError(
                f"{path}: experiment {name!r} needs `run:` (the trainable, e.g. DEPO, IPPO or PPO)."
            )
        for key in ("stop", "config"):
            if spec.get(key) is not None and not isinstance(spec[key], dict):
                raise UserInputError(f"{path}: {name}.{key} must be a mapping; got {spec[key]!r}.")
    return data


def parse_json_option(text: Optional[str], option: str) -> Dict[str, Any]:
    """``--stop`` / ``--config`` values: a JSON object (or YAML flow mapping)."""
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise UserInputError(f"{option} {text!r} is neither JSON nor YAML: {e}") from None
    if not isinstance(value, dict):
        raise UserInputError(
            f"{option} must be a JSON object such as '{{\"training_iteration\": 5}}'; got {text!r}."
        )
    return value


def flatten_stop(stop: Dict[str, Any], prefix: str = "") -> Dict[str, Any]:
    """Nested stop mappings become Tune's "a/b" keys."""
    flat = {}
    for key, value in stop.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten_stop(value, full + "/"))
        else:
            flat[full] = value
    return flat


# ---- trainables and keys ------------------------------------------------------


def resolve_trainable(name: str, source: str = "<command line>"):
    """The trainable class registered under ``name`` (DEPO, IPPO, PPO, ...)."""
    from ray.rllib.algorithms.registry import ALGORITHMS
    from ray.tune.registry import TRAINABLE_CLASS, _global_registry, get_trainable_cls

    import rllib_depo  # noqa: F401  (registers "DEPO" and "IPPO" with Tune)

    if not isinstance(name, str):
        raise UserInputError(
            f"{source}: `run: {name!r}` must be the name of a registered trainable (DEPO, IPPO, PPO, ...)."
        )
    if _global_registry.contains(TRAINABLE_CLASS, name):
        return get_trainable_cls(name)
    if name in ALGORITHMS:
        return ALGORITHMS[name]()[0]
    known = ["DEPO", "IPPO"] + sorted(ALGORITHMS)
    raise UserInputError(
        f"{source}: `run: {name}` is not a registered trainable.{did_you_mean(name, known)} "
        f"Known RLlib algorithms: {', '.join(known)}; register others with ray.tune.register_trainable."
    )


def _check_config_keys(config: Dict[str, Any], config_cls, where: str) -> None:
    for key, value in config.items():
        problem = unknown_key_message(str(key), config_cls, where)
        if problem or str(key).startswith("_"):
            raise UserInputError(
                problem or f"{where}: config key {key!r} is private to RLlib; leave it out."
            )
        if key == "evaluation_config" and isinstance(value, dict):
            _check_config_keys(value, config_cls, f"{where} (evaluation_config)")


def check_stop_keys(stop: Dict[str, Any], where: str) -> None:
    for key, value in stop.items():
        if key == "timesteps_total":
            raise UserInputError(
                f"{where}: stop key 'timesteps_total' is not reported by RLlib 2.61's new API "
                "stack; use 'num_env_steps_sampled_lifetime'."
            )
        if key not in _TOP_LEVEL_STOP_KEYS and not any(
            p.fullmatch(key) for p in _STOP_KEY_PATTERNS
        ):
            raise UserInputError(
                f"{where}: unknown stop key {key!r}.{did_you_mean(key, _example_stop_keys())} Tune "
                "would only warn and train until another criterion stops it. Valid keys are result "
                f"metrics such as {', '.join(_TOP_LEVEL_STOP_KEYS[:3])}, env_runners/episode_return_mean, "
                "evaluation/ensemble/episode_return_mean."
            )
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserInputError(f"{where}: stop value {key}: {value!r} must be a number.")


def first_variant(value):
    """A concrete config with every ``grid_search`` replaced by its first value, for checks."""
    if isinstance(value, dict):
        if (
            set(value) == {"grid_search"}
            and isinstance(value["grid_search"], list)
            and value["grid_search"]
        ):
            return first_variant(value["grid_search"][0])
        return {k: first_variant(v) for k, v in value.items()}
    return value


def deep_merge(base: Dict[str, Any], overrides: Dict[str, Any]) -> Dict[str, Any]:
    """``overrides`` over ``base``, merging nested mappings (model_config, evaluation_config)
    key by key, as RLlib's old ``rllib train --config`` did."""
    out = dict(base)
    for key, value in overrides.items():
        if (
            isinstance(value, dict)
            and isinstance(out.get(key), dict)
            and set(value) != {"grid_search"}
        ):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def seeded_trials(config: Dict[str, Any], seed: Optional[int], num_samples: int, where: str):
    """(config, Tune num_samples): with a seed and M samples, one trial per seed
    seed, seed + 1, ..., seed + M - 1 (a grid), so seeds never repeat."""
    if not isinstance(num_samples, int) or num_samples < 1:
        raise UserInputError(f"--num-samples {num_samples!r} must be an integer >= 1.")
    config = dict(config)
    if seed is not None:
        config["seed"] = seed
    if num_samples > 1 and isinstance(config.get("seed"), dict):
        raise UserInputError(
            f"{where}: the file searches over `seed` already ({config['seed']}); drop --num-samples "
            "or the seed search."
        )
    if num_samples > 1 and isinstance(config.get("seed"), int):
        config["seed"] = {"grid_search": [config["seed"] + i for i in range(num_samples)]}
        return config, 1
    return config, num_samples


def prepare(
    name: str,
    spec: Dict[str, Any],
    source: str,
    *,
    config_overrides: Optional[Dict[str, Any]] = None,
    stop_overrides: Optional[Dict[str, Any]] = None,
    seed: Optional[int] = None,
    num_samples: int = 1,
) -> Experiment:
    """Check one experiment completely (keys, values, env, spaces) before any work starts."""
    trainable = resolve_trainable(spec["run"], f"{source}: {name}")
    config = deep_merge(dict(spec.get("config") or {}), config_overrides or {})
    env = spec.get("env", config.pop("env", None))
    if env is None:
        raise UserInputError(f"{source}: experiment {name!r} needs `env:` (e.g. env: Hopper-v5).")
    stop = flatten_stop(dict(spec.get("stop") or {}))
    stop.update(flatten_stop(stop_overrides or {}))
    check_stop_keys(stop, f"{source}: {name}.stop")
    config, samples = seeded_trials(config, seed, num_samples, f"{source}: {name}")

    from ray.rllib.algorithms.algorithm import Algorithm

    if isinstance(trainable, type) and issubclass(trainable, Algorithm):
        _check_config_keys(config, type(trainable.get_default_config()), f"{source}: {name}.config")
        check_env_exists(env)
        check = trainable.get_default_config()
        try:
            check.update_from_dict(to_attribute_names(first_variant(config)))
            check.environment(env)
            check.validate()
            preflight_env(trainable, check)
        except UserInputError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError) as e:
            raise UserInputError(f"{source}: {name}: {e}") from None
        config = with_observation_filter(trainable, config)
    return Experiment(
        name=name,
        run=spec["run"],
        env=env,
        stop=stop,
        config=to_attribute_names(config),
        source=source,
        trainable=trainable,
        num_samples=samples,
    )


def with_observation_filter(trainable, config: Dict[str, Any]) -> Dict[str, Any]:
    """``observation_filter: MeanStdFilter`` for algorithms that ignore it on RLlib's new
    stack (all but DEPO and IPPO): RLlib's MeanStdFilter connector put into the config
    (updating in training, frozen in evaluation), as old RLlib tuned examples meant."""
    from rllib_depo.depo import DEPO
    from rllib_depo.observation_filter import mean_std_filter_settings

    if issubclass(trainable, DEPO) or config.get("observation_filter") != "MeanStdFilter":
        return config
    return mean_std_filter_settings(config)


def check_env_exists(env) -> None:
    """An env id that neither gymnasium nor Tune knows is an error naming the nearest id."""
    if isinstance(env, str):
        import gymnasium as gym
        from ray.tune.registry import ENV_CREATOR, _global_registry

        if not _global_registry.contains(ENV_CREATOR, env):
            try:
                module, _, name = env.rpartition(":")
                if module:  # gymnasium's "module:EnvId": the module registers the env
                    importlib.import_module(module)
                gym.spec(name)
            except ImportError as e:
                raise UserInputError(
                    f'env {env!r}: cannot import module {module!r} ({e}); gymnasium\'s "module:EnvId" '
                    "ids need that module on the Python path."
                ) from None
            except gym.error.Error as e:
                ids = list(gym.envs.registry)
                raise UserInputError(
                    f"env {env!r} does not exist: {e}.{did_you_mean(env, ids)} Use a gymnasium id "
                    '(MuJoCo tasks: `pip install "gymnasium[mujoco]"`, ids like Hopper-v5) or register '
                    "the env with ray.tune.register_env."
                ) from None


def preflight_env(algo_cls, config) -> None:
    """Make one env copy (so it fails here, not in an actor) and check DEPO's spaces."""
    from rllib_depo.depo import DEPO
    from rllib_depo.spaces import probe_env_spaces, probe_module_spaces

    check_env_exists(config.env)
    if issubclass(algo_cls, DEPO):
        from rllib_depo.spaces import check_spaces

        check_spaces(*probe_module_spaces(config))
    else:
        probe_env_spaces(config)


# ---- running ------------------------------------------------------------------
