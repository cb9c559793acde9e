"""Evaluate a saved DEPO / IPPO / PPO checkpoint in this process, and record a video.

No Ray cluster, learners or remote env runners are started: the algorithm's
config is read from the checkpoint, one local ``SingleAgentEnvRunner`` is built
from it, and it receives the trained module (from the learner's checkpoint, the
source of truth) and the env-runner connector states (observation filters).
A DEPO module then acts as the chosen aggregation (Eq. 6 average, Table 3's
median / elite / voting) or as one member.
"""

import functools
import os
import pickle
from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np

from rllib_depo.tools.errors import UserInputError

_RL_MODULE_PATH = os.path.join("learner_group", "learner", "rl_module")


@dataclass
class EvaluationResult:
    policy: str
    returns: List[float]
    lengths: List[int]

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))


def load_checkpoint_config(path: str):
    """(algorithm class, its AlgorithmConfig) saved in an RLlib algorithm checkpoint."""
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
    from ray.rllib.algorithms.ppo import PPO

    path = os.path.abspath(os.path.expanduser(path))
    if not os.path.exists(path):
        raise UserInputError(
            f"checkpoint {path!r} does not exist. Give the folder `algo.save_to_path()` or Tune wrote (…/checkpoint_000010)."
        )
    meta_file = os.path.join(path, "class_and_ctor_args.pkl")
    if (
        not os.path.isdir(path)
        or not os.path.exists(meta_file)
        or not os.path.exists(os.path.join(path, "rllib_checkpoint.json"))
    ):
        raise UserInputError(
            f"{path!r} is not an RLlib algorithm checkpoint (no rllib_checkpoint.json / "
            "class_and_ctor_args.pkl in it). Give a folder written by `algo.save_to_path()` or a "
            "Tune trial's checkpoint_NNNNNN folder."
        )
    import rllib_depo  # noqa: F401  (the checkpoint's classes must be importable)

    try:
        with open(meta_file, "rb") as f:
            meta = pickle.load(f)
    except Exception as e:  # unpickling a class from a package that is not installed
        raise UserInputError(
            f"cannot read {meta_file}: {type(e).__name__}: {e}. Install the package that trained it."
        ) from None
    algo_cls = meta.get("class")
    if not (isinstance(algo_cls, type) and issubclass(algo_cls, Algorithm)):
        raise UserInputError(f"{path!r} holds a {algo_cls!r} checkpoint, not an RLlib algorithm's.")
    if not issubclass(algo_cls, PPO):
        raise UserInputError(
            f"{path!r} is a checkpoint of {algo_cls.__name__}, not of DEPO, IPPO or PPO: "
            "`rllib-depo evaluate` evaluates DEPO-family and PPO checkpoints. Use "
            f"{algo_cls.__name__}.from_checkpoint(path) and its own evaluate()."
        )
    args, _ = meta["ctor_args_and_kwargs"]
    state = args[0]
    config = AlgorithmConfig.from_state(state) if isinstance(state, dict) else state
    from rllib_depo.tools.tuned_examples import check_env_exists

    check_env_exists(config.env)  # e.g. an id registered only in the training script
    return algo_cls, config


class CheckpointPolicy:
    """The trained module of a checkpoint inside one local env runner."""

    def __init__(
        self,
        path: str,
        *,
        num_envs: Optional[int] = None,
        render: bool = False,
        seed: Optional[int] = None,
    ):
        from ray.rllib.core.rl_module.rl_module import RLModule
        from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

        from rllib_depo.callbacks import unwrap_module
        from rllib_depo.depo import DEPO

        self.path = os.path.abspath(os.path.expanduser(path))
        self.algo_cls, config = load_checkpoint_config(self.path)
        self.is_depo = issubclass(self.algo_cls, DEPO)
        self.num_policies = int(config.num_policies) if self.is_depo else 1
        # The evaluation config (its overrides applied, in_evaluation set): e.g. an
        # observation filter that applies the checkpoint's statistics without updating them.
        cfg = (config.get_evaluation_config_object() or config).copy(copy_frozen=False)
        env_config = dict(cfg.env_config or {})
        if render:
            env_config["render_mode"] = "rgb_array"
        self.frames: List[np.ndarray] = []
        self._recording = False
        cfg.environment(env_config=env_config)
        cfg.env_runners(
            num_env_runners=0,
            # One env copy: RLlib keeps the first N episodes that finish, which with
            # several copies would favour short episodes.
            num_envs_per_env_runner=num_envs or 1,
            create_env_on_local_worker=True,
        )
        cfg.learners(num_learners=0, num_gpus_per_learner=0)
        if seed is not None:
            cfg.debugging(seed=seed)
        if render:
            # The config (and its callbacks) is deep-copied into the runner: the callback
            # finds this object's frame list through a module-level registry.
            _FRAME_SINKS[id(self)] = self
            grab = functools.partial(_grab_frame, id(self))
            cfg.callbacks(on_episode_start=grab, on_episode_step=grab)
        cfg.in_evaluation = True  # sub-env routing rules are for training
        self._config = cfg
        self.runner = SingleAgentEnvRunner(config=cfg)
        # Weights: the learner's module (the env runner's copy may lag a sync behind).
        module_dir = os.path.join(self.path, _RL_MODULE_PATH, "default_policy")
        if not os.path.isdir(module_dir):
            raise UserInputError(
                f"{self.path!r} has no trained module at {module_dir}; the checkpoint is incomplete."
            )
        trained = RLModule.from_checkpoint(module_dir)
        self.module = unwrap_module(self.runner.module)
        self.module.set_state(trained.get_state(inference_only=True))
        for name in ("env_to_module_connector", "module_to_env_connector"):
            d = os.path.join(self.path, "env_runner", name)
            connector = getattr(self.runner, "_" + name.replace("_connector", ""), None)
            if os.path.isdir(d) and connector is not None:
                connector.restore_from_path(d)

    # -- policies -----------------------------------------------------------------

    def set_policy(self, aggregation: Optional[str] = None, member: Optional[int] = None) -> str:
        """Act as ``member`` k, as ``aggregation``, or (neither) as the checkpoint's configured policy."""
        from rllib_depo.names import AGGREGATIONS

        if not self.is_depo:
            if aggregation is not None or member is not None:
                raise UserInputError(
                    f"{self.path} is a {self.algo_cls.__name__} checkpoint with one policy: "
                    "an aggregation or a member applies to DEPO / IPPO ensembles."
                )
            return "policy"
        if member is not None:
            if not 0 <= member < self.num_policies:
                raise UserInputError(
                    f"member={member} is out of range: this ensemble has members 0..{self.num_policies - 1}."
                )
            self.module.set_policy_mode(member)
            return f"member_{member}"
        if aggregation is not None and aggregation not in AGGREGATIONS:
            raise UserInputError(
                f"aggregation={aggregation!r} is unknown: use one of {', '.join(AGGREGATIONS)}."
            )
        mode = aggregation or self.module.aggregation
        self.module.set_policy_mode(mode)
        return mode

    def chosen_members(self) -> Dict[str, int]:
        """The elite and median members the checkpoint recorded (-1: never evaluated)."""
        return {
            "elite": int(self.module.elite_member.item()),
            "median": int(self.module.median_member.item()),
        }

    def select_members(self, num_episodes: int, explore: bool = False) -> List[EvaluationResult]:
        """Score every member and record the elite / median, as `DEPO.evaluate` does
        (the median is the lower middle one for even K); returns the members' results."""
        from rllib_depo.depo import elite_and_median

        runs = [self.run(num_episodes, member=k, explore=explore) for k in range(self.num_policies)]
        self.module.set_selected_members(*elite_and_median([r.mean for r in runs]))
        return runs

    # -- episodes -----------------------------------------------------------------

    def run(
        self,
        num_episodes: int,
        aggregation: Optional[str] = None,
        member: Optional[int] = None,
        explore: bool = False,
    ) -> EvaluationResult:
        if not isinstance(num_episodes, int) or num_episodes < 1:
            raise UserInputError(f"num_episodes={num_episodes!r} must be an integer >= 1.")
        name = self.set_policy(aggregation, member)
        episodes = self.runner.sample(num_episodes=num_episodes, explore=explore)
        done = [e for e in episodes if e.is_done][:num_episodes]
        return EvaluationResult(
            name, [float(e.get_return()) for e in done], [int(len(e)) for e in done]
        )

    def record(
        self,
        out_path: str,
        aggregation: Optional[str] = None,
        member: Optional[int] = None,
        explore: bool = False,
        fps: int = 30,
    ) -> EvaluationResult:
        """Run one episode and write its frames to ``out_path`` (.gif, or .mp4 with imageio-ffmpeg)."""
        check_video_path(out_path)
        self.frames = []
        self._recording = True
        try:
            result = self.run(1, aggregation, member, explore)
        finally:
            self._recording = False
        if not self.frames:
            raise UserInputError(
                f"env {self._config.env!r} rendered no frames with render_mode='rgb_array'."
            )
        write_video(self.frames, out_path, fps=fps, env_fps=self._env_fps())
        return result

    def _env_fps(self) -> int:
        meta = getattr(self.runner.env.unwrapped, "metadata", None) or {}
        return int(meta.get("render_fps") or 30)

    def close(self):
        _FRAME_SINKS.pop(id(self), None)
        self.runner.stop()


_FRAME_SINKS: Dict[int, CheckpointPolicy] = {}


def _grab_frame(sink_id, *, env, env_index, **kwargs):
    """``on_episode_start`` / ``on_episode_step``: keep sub-env 0's rendered frame."""
    sink = _FRAME_SINKS.get(sink_id)
    if sink is not None and sink._recording and env_index == 0:
        try:
            frame = env.envs[env_index].render()
        except Exception as e:  # no OpenGL backend (MuJoCo) or no rgb_array mode
            raise UserInputError(
                f"recording a video: rendering the env failed ({type(e).__name__}: {e}). MuJoCo renders "
                "offscreen with MUJOCO_GL=egl (needs libEGL, e.g. an NVIDIA driver or Mesa) or "
                "MUJOCO_GL=osmesa (software; Debian/Ubuntu package libosmesa6)."
            ) from None
        if frame is not None:
            sink.frames.append(np.asarray(frame))


def check_video_path(out_path: str) -> None:
    ext = os.path.splitext(out_path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise UserInputError(f"video path {out_path!r}: the file name must end in .gif or .mp4.")
    parent = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(parent):
        raise UserInputError(f"video path {out_path!r}: folder {parent} does not exist.")
    if ext == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise UserInputError(
                "an .mp4 video needs `pip install imageio imageio-ffmpeg`; or write a .gif (Pillow, installed)."
            ) from None


def write_video(
    frames: List[np.ndarray], out_path: str, fps: int = 30, env_fps: int = 30, max_side: int = 320
) -> None:
    """Frames (H, W, 3 uint8) to a GIF (Pillow) or MP4 (imageio-ffmpeg), at about ``fps``."""
    from PIL import Image

    step = max(1, int(round(env_fps / fps)))
    images = []
    for frame in frames[::step]:
        img = Image.fromarray(np.asarray(frame, dtype=np.uint8))
        img.thumbnail((max_side, max_side))
        images.append(img)
    real_fps = env_fps / step
    if out_path.lower().endswith(".gif"):
        images[0].save(
            out_path, save_all=True, append_images=images[1:], duration=int(1000 / real_fps), loop=0
        )
    else:
        import imageio

        with imageio.get_writer(out_path, fps=real_fps) as w:
            for img in images:
                w.append_data(np.asarray(img))
