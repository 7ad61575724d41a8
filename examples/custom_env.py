"""Train on your own Gymnasium env: register it under an id, then train as on any other.

    python examples/custom_env.py

The env here is a point mass on a line, pushed by a force in [−1, 1] and paid for staying
near the origin. Anything with a flat Box observation and a Box or Discrete action space works.
"""

import gymnasium as gym
import numpy as np

import hapg


class PointMass(gym.Env):
    """x'' = force; reward −x² per step; starts at x ∈ [−1, 1] at rest."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.state = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-1.0, 1.0), 0.0])
        return self.state.copy(), {}

    def step(self, action):
        force = float(np.clip(action[0], -1.0, 1.0))
        x, v = self.state
        v += 0.1 * force
        x += 0.1 * v
        self.state = np.array([x, v])
        return self.state.copy(), -(x**2), False, False, {}


# Module level, so that the sampler's worker processes (which import this file) register it too.
gym.register("PointMass-v0", entry_point=PointMass, max_episode_steps=50)


def main() -> None:
    model = hapg.REINFORCE("PointMass-v0", seed=0, hidden_sizes=(16,), lr=0.01, verbose=0)
    before, _ = model.evaluate(episodes=20)
    model.learn(100_000)
    after, _ = model.evaluate(episodes=20)
    print(f"PointMass-v0 return: {before:.2f} before training, {after:.2f} after (0 is best)")


if __name__ == "__main__":
    main()
