"""Which keys a dict config may hold: one rule for dict configs (Tune) and YAML files.

RLlib's ``AlgorithmConfig.update_from_dict`` sets any key it is given as an
attribute, so a typo (``num_polices``) trains with the default, and a key that
names one of the config's read-only properties (``model_config``) crashes. DEPO's
and IPPO's configs check every key here first; the YAML runner checks with the
same rule for any algorithm.
"""

import difflib
import functools
from typing import Any, Dict, Iterable, List, Optional

# Keys that name something other than the attribute they set.
RENAMED_KEYS = {"model_config": "_model_config"}
# Keys refused with an explanation.
REJECTED_KEYS = {
    "model": "`model` configures the old API stack's ModelV2 and is ignored on the new "
    "stack DEPO and RLlib 2.61 use; put network settings under `model_config` "
    "(e.g. model_config: {fcnet_hiddens: [256, 256], fcnet_activation: relu})",
}
# Old-style names `update_from_dict` translates (AlgorithmConfig._translate_special_keys).
OLD_ALIASES = (
    "callbacks",
    "create_env_on_driver",
    "custom_eval_function",
    "framework",
    "input",
    "lambda",
    "num_cpus_for_driver",
    "num_workers",
)


def nearest(word: str, candidates: Iterable[str]) -> Optional[str]:
    """The closest candidate to ``word`` (difflib ratio), or None when nothing is close."""
    match = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.5)
    return match[0] if match else None


def did_you_mean(word: str, candidates: Iterable[str]) -> str:
    guess = nearest(word, candidates)
    return f" Did you mean {guess!r}?" if guess else ""


@functools.lru_cache(maxsize=None)
def _valid_keys(config_cls) -> frozenset:
    config = config_cls()
    keys = {k for k in config.to_dict() if not k.startswith("_")}
    keys |= {config._translate_special_keys(k, warn_deprecated=False) for k in list(keys)}
    keys |= set(OLD_ALIASES) | {"train_batch_size_per_learner", "num_envs_per_env_runner"}
    keys |= set(RENAMED_KEYS)
    return frozenset(keys - set(REJECTED_KEYS))


def valid_config_keys(config_cls) -> List[str]:
    """Every public key ``update_from_dict`` understands for configs of ``config_cls``."""
    return sorted(_valid_keys(config_cls))


def unknown_key_message(key: str, config_cls, where: str) -> Optional[str]:
    """Why ``key`` cannot be set on a ``config_cls`` (None when it can).

    Private keys (``_...``, RLlib's own round trips through ``to_dict``) and Tune's
    ``__trial_info__`` pass.
    """
    if key.startswith("_"):
        return None
    if key in REJECTED_KEYS:
        return f"{where}: config key {key!r}: {REJECTED_KEYS[key]}."
    valid = _valid_keys(config_cls)
    if key in valid:
        return None
    return (
        f"{where}: unknown config key {key!r}.{did_you_mean(key, valid)} RLlib would accept it "
        "silently and train with the default; `rllib-depo keys RUN` lists the valid keys."
    )


def to_attribute_names(config: Dict[str, Any]) -> Dict[str, Any]:
    """``model_config`` -> ``_model_config`` (also inside ``evaluation_config``)."""
    out = {RENAMED_KEYS.get(k, k): v for k, v in config.items()}
    if isinstance(out.get("evaluation_config"), dict):
        out["evaluation_config"] = to_attribute_names(out["evaluation_config"])
    return out
