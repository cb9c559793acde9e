"""An env that fails on its 50th step: a trial error for the command line's exit status."""

import gymnasium as gym


class FailingPendulum(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self):
        self.env = gym.make("Pendulum-v1")
        self.observation_space = self.env.observation_space
        self.action_space = self.env.action_space
        self.steps = 0

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed)

    def step(self, action):
        self.steps += 1
        if self.steps >= 50:
            raise RuntimeError("the env failed on purpose")
        return self.env.step(action)


gym.register("FailingPendulum-v0", entry_point=FailingPendulum, max_episode_steps=200)
