"""DEPO's env runner: RLlib's `SingleAgentEnvRunner` whose state resumes sampling exactly.

RLlib 2.61 checkpoints an env runner's connector states and step counter only.
A runner restored in a new process therefore reseeds its process's random
generators from ``config.seed`` and starts new episodes, so training after a
restore differs from an uninterrupted run. `DEPOEnvRunner.get_state()` adds
(key `RESUME_STATE_KEY`, one pickled ``bytes`` blob):

- the random generators of its process (python ``random``, numpy's global
  generator, torch's CPU and CUDA generators): action sampling here, and, when
  the learner runs in the same process, minibatch shuffling and bootstrap masks;
- the vector env: every sub-env's wrapper chain, attribute by attribute
  (``TimeLimit._elapsed_steps``, the env's ``np_random``, ...), MuJoCo's complete
  ``MjData`` (physics state, warm start and derived quantities) and the vector
  env's own buffers and autoreset flags;
- the in-progress episodes, the episode chunks already returned (for episode
  metrics), and the cached env-to-module output of the last observation.

An env with an attribute that cannot be pickled (a handle to an external
simulator, ``AsyncVectorEnv``'s worker processes) is not captured: a warning
says so, and a restored runner starts new episodes (RLlib's behaviour).
"""

import functools
import logging
import pickle
import random
import types
import zlib
from collections import defaultdict
from typing import Any, Dict, List, Optional, Tuple

import gymnasium as gym
import numpy as np
import torch
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.checkpoints import Checkpointable

from rllib_depo.names import RESUME_STATE_KEY

logger = logging.getLogger(__name__)

_FORMAT_VERSION = 1

# Attributes that describe an env rather than its progress, or that are other envs.
_STATIC_ATTRS = frozenset(
    {
        "env",
        "envs",
        "env_fns",
        "spec",
        "_spec",
        "_cached_spec",
        "metadata",
        "_metadata",
        "render_mode",
        "observation_space",
        "action_space",
        "_observation_space",
        "_action_space",
        "single_observation_space",
        "single_action_space",
        "_saved_kwargs",
        "_ezpickle_args",
        "_ezpickle_kwargs",
        "mujoco_renderer",
    }
)
_CODE_TYPES = (
    types.FunctionType,
    types.MethodType,
    types.BuiltinFunctionType,
    types.ModuleType,
    functools.partial,
    type,
)


# ---- random generators of this process --------------------------------------


def get_rng_state() -> Dict[str, Any]:
    """States of python's, numpy's and torch's global random generators (this process)."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "torch_cuda": None,
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Dict[str, Any]) -> None:
    """Restores what `get_rng_state` returned."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    cuda = state.get("torch_cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


# ---- envs ---------------------------------------------------------------------


class _Uncapturable(Exception):
    """An env holds state this module cannot save."""


def _mujoco():
    try:
        import mujoco

        return mujoco
    except ImportError:
        return None


def _layers(env) -> List[Any]:
    """``env``, then every env it wraps (``.env``), innermost last."""
    layers = [env]
    while isinstance(getattr(layers[-1], "env", None), (gym.Env, gym.vector.VectorEnv)):
        layers.append(layers[-1].env)
    return layers


def _capture_layer(layer) -> Dict[str, Tuple[str, bytes]]:
    """A layer's progress: its instance attributes, pickled one by one."""
    mujoco = _mujoco()
    out = {}
    for name, value in vars(layer).items():
        if name in _STATIC_ATTRS or isinstance(
            value, (gym.Env, gym.vector.VectorEnv, gym.Space) + _CODE_TYPES
        ):
            continue
        if mujoco is not None and isinstance(value, mujoco.MjModel):
            continue  # Static (an env that edits its model at run time is not covered).
        if mujoco is not None and isinstance(value, mujoco.MjData):
            # Everything, including warm start and derived quantities (xpos, contact
            # forces) that some envs read before their next step.
            out[name] = ("mjdata", zlib.compress(pickle.dumps(value), 1))
            continue
        try:
            out[name] = ("pickle", pickle.dumps(value))
        except Exception as e:  # noqa: BLE001 - any pickling failure means "cannot capture".
            raise _Uncapturable(
                f"{type(layer).__name__}.{name} ({type(value).__name__}) cannot be pickled: {e}"
            )
    return out


def _restore_layer(layer, attrs: Dict[str, Tuple[str, bytes]]) -> None:
    mujoco = _mujoco()
    for name, (kind, blob) in attrs.items():
        current = getattr(layer, name, None)
        if kind == "mjdata":
            saved = pickle.loads(zlib.decompress(blob))
            model = getattr(layer, "model", None)
            if isinstance(current, mujoco.MjData) and isinstance(model, mujoco.MjModel):
                mujoco.mj_copyData(current, model, saved)
            else:
                setattr(layer, name, saved)
            continue
        saved = pickle.loads(blob)
        # In place where possible: other objects may hold references to these.
        if isinstance(current, np.random.Generator) and isinstance(saved, np.random.Generator):
            current.bit_generator.state = saved.bit_generator.state
        elif isinstance(current, np.random.RandomState) and isinstance(
            saved, np.random.RandomState
        ):
            current.set_state(saved.get_state())
        elif isinstance(current, random.Random) and isinstance(saved, random.Random):
            current.setstate(saved.getstate())
        elif (
            isinstance(current, np.ndarray)
            and isinstance(saved, np.ndarray)
            and current.shape == saved.shape
            and current.dtype == saved.dtype
            and current.flags.writeable
        ):
            current[...] = saved
        else:
            setattr(layer, name, saved)


def _signature(layers) -> List[str]:
    return [type(layer).__qualname__ for layer in layers]


def capture_vector_env(env) -> Dict[str, Any]:
    """The progress of a vector env and of all its sub-envs (raises `_Uncapturable`)."""
    layers = _layers(env)
    base = layers[-1]
    sub_envs = getattr(base, "envs", None)
    if not isinstance(base, gym.vector.SyncVectorEnv) or sub_envs is None:
        raise _Uncapturable(
            f"the vector env is a {type(base).__name__}, not a gymnasium SyncVectorEnv "
            "(gym_env_vectorize_mode='sync'), whose sub-envs live in this process"
        )
    subs = []
    for sub in sub_envs:
        sub_layers = _layers(sub)
        subs.append(
            {"types": _signature(sub_layers), "layers": [_capture_layer(l) for l in sub_layers]}
        )
    return {
        "types": _signature(layers),
        "layers": [_capture_layer(l) for l in layers],
        "sub_envs": subs,
    }


def restore_vector_env(env, state: Dict[str, Any]) -> Optional[str]:
    """Loads `capture_vector_env`'s output into ``env``; returns why not, if it cannot."""
    layers = _layers(env)
    sub_envs = getattr(layers[-1], "envs", None)
    if (
        _signature(layers) != state["types"]
        or sub_envs is None
        or len(sub_envs) != len(state["sub_envs"])
    ):
        return "the checkpoint's vector env has a different structure or number of sub-envs"
    sub_layers = [_layers(sub) for sub in sub_envs]
    for sub, saved in zip(sub_layers, state["sub_envs"]):
        if _signature(sub) != saved["types"]:
            return f"the checkpoint's sub-env is {saved['types']}, this one {_signature(sub)}"
    for layer, attrs in zip(layers, state["layers"]):
        _restore_layer(layer, attrs)
    for sub, saved in zip(sub_layers, state["sub_envs"]):
        for layer, attrs in zip(sub, saved["layers"]):
            _restore_layer(layer, attrs)
    return None


# ---- the env runner -------------------------------------------------------------


class DEPOEnvRunner(SingleAgentEnvRunner):
    """`SingleAgentEnvRunner` whose state (and so the checkpoint) resumes sampling exactly.

    DEPO's default ``env_runner_cls``. Sampling is unchanged; ``get_state()``
    adds, under `RESUME_STATE_KEY`, this process's random generator states, the
    vector env's progress and the in-progress episodes (see the module
    docstring). ``set_state()`` loads them only into the runner they came from
    (same worker index, training or evaluation), so RLlib's syncing of a
    restarted remote runner from the local one touches neither envs nor RNGs.
    """

    @override(SingleAgentEnvRunner)
    def __init__(self, *, config, **kwargs):
        super().__init__(config=config, **kwargs)
        self._depo_warned = False

    @override(Checkpointable)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> Dict[str, Any]:
        state = super().get_state(components, not_components=not_components, **kwargs)
        if self._check_component(RESUME_STATE_KEY, components, not_components):
            state[RESUME_STATE_KEY] = pickle.dumps(self._get_resume_state())
        return state

    @override(Checkpointable)
    def set_state(self, state: Dict[str, Any]) -> None:
        super().set_state(state)
        if RESUME_STATE_KEY in state:
            self._set_resume_state(pickle.loads(state[RESUME_STATE_KEY]))

    def _get_resume_state(self) -> Dict[str, Any]:
        resume = {
            "version": _FORMAT_VERSION,
            "worker_index": self.worker_index,
            "in_evaluation": bool(self.config.in_evaluation),
            "rng": get_rng_state(),
            "env": None,
            "problem": None,
        }
        if self.env is None:
            return resume
        try:
            env_state = capture_vector_env(self.env)
            episodes = pickle.dumps(
                {
                    "needs_initial_reset": self._needs_initial_reset,
                    "ongoing": self._ongoing_episodes,
                    "ongoing_for_metrics": dict(self._ongoing_episodes_for_metrics),
                    "done_for_metrics": self._done_episodes_for_metrics,
                    "cached_to_module": self._cached_to_module,
                    "shared_data": self._shared_data,
                }
            )
        except _Uncapturable as e:
            resume["problem"] = str(e)
        except Exception as e:  # noqa: BLE001 - e.g. an episode's custom_data does not pickle.
            resume["problem"] = f"the in-progress episodes cannot be pickled: {e}"
        else:
            resume["env"] = {"env": env_state, "episodes": episodes}
        if resume["problem"] is not None and not self._depo_warned:
            self._depo_warned = True
            logger.warning(
                "DEPO checkpoint: the env state of env runner %s cannot be saved (%s). A run "
                "restored from this checkpoint starts new episodes and will not repeat an "
                "uninterrupted run exactly (model, optimizer, KL coefficients and random "
                "generators are still restored).",
                self.worker_index,
                resume["problem"],
            )
        return resume

    def _set_resume_state(self, resume: Dict[str, Any]) -> None:
        if resume.get("version") != _FORMAT_VERSION:
            logger.warning(
                "DEPO: ignoring an env runner resume state of unknown format %r.",
                resume.get("version"),
            )
            return
        # Only into the runner the state came from (RLlib also pushes the local
        # runner's state into restarted remote runners and, in `Algorithm.set_state`,
        # into the local evaluation runner).
        if resume["worker_index"] != self.worker_index or resume["in_evaluation"] != bool(
            self.config.in_evaluation
        ):
            return
        set_rng_state(resume["rng"])
        if self.env is None:
            return
        saved = resume.get("env")
        problem = resume.get("problem")
        episodes = None
        if saved is None and problem is None:
            problem = "the checkpoint's env runner had no env (remote env runners sampled)"
        elif saved is not None:
            try:
                episodes = pickle.loads(saved["episodes"])
            except Exception as e:  # noqa: BLE001 - e.g. tensors of a device this machine lacks.
                problem = f"the in-progress episodes cannot be loaded: {e}"
            else:
                problem = restore_vector_env(self.env, saved["env"])
        if problem is not None:
            logger.warning(
                "DEPO restore: env runner %s starts new episodes, so training will not repeat "
                "an uninterrupted run exactly: %s.",
                self.worker_index,
                problem,
            )
            return
        self._needs_initial_reset = episodes["needs_initial_reset"]
        self._ongoing_episodes = episodes["ongoing"]
        self._ongoing_episodes_for_metrics = defaultdict(list, episodes["ongoing_for_metrics"])
        self._done_episodes_for_metrics = episodes["done_for_metrics"]
        self._cached_to_module = episodes["cached_to_module"]
        self._shared_data = episodes["shared_data"]


# ---- remote env runners' resume states (in DEPO's algorithm state) ---------------


def remote_resume_states(group) -> Optional[Dict[int, bytes]]:
    """Worker index -> resume state of every remote env runner of ``group`` (None without
    remote runners). RLlib checkpoints the local env runner only; `DEPO.get_state` keeps
    these under ``REMOTE_RESUME_STATE_KEY`` so a restored run samples what an
    uninterrupted one would have."""
    if group is None or group.num_remote_env_runners() == 0:
        return None
    # (worker index = actor id in the group.)
    results = group.foreach_env_runner(
        lambda r: (r.worker_index, r.get_state(components=RESUME_STATE_KEY).get(RESUME_STATE_KEY)),
        local_env_runner=False,
    )
    return {i: s for i, s in results if s is not None}


def restore_remote_resume_states(group, remote: Dict[int, bytes]) -> None:
    """Gives every healthy remote env runner of ``group`` its saved resume state; warns
    about runners the state has none for (they start new episodes)."""
    if group is None or group.num_remote_env_runners() == 0:
        return
    ids = set(group.healthy_worker_ids())
    for i in sorted(ids & set(remote)):
        group.foreach_env_runner(
            lambda r, _s=remote[i]: r.set_state({RESUME_STATE_KEY: _s}),
            remote_worker_ids=[i],
            local_env_runner=False,
        )
    missing = sorted(ids - set(remote))
    if missing:
        logger.warning(
            "DEPO restore: the checkpoint holds no env state for remote env runner(s) %s "
            "(it has %d; saved with fewer remote runners or without DEPOEnvRunner); they "
            "start new episodes, so training will not repeat an uninterrupted run exactly.",
            missing,
            len(remote),
        )
