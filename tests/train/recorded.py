"""The one small recorded expert dataset that the data tests share: its arguments and its generation."""

import jax

from trackvla_jax.sim.env import EnvConfig
from trackvla_jax.train import record

CFG = EnvConfig(split="STT", num_views=1, image_size=32)
KEY = jax.random.PRNGKey(3)
EPISODES, STEPS = 4, 40


def generate_small(out, num_worlds=2, shard_episodes=2, num_episodes=EPISODES, steps=STEPS):
    return record.generate(
        CFG, out, num_episodes, KEY, num_worlds=num_worlds, shard_episodes=shard_episodes, steps=steps,
        progress=False,
    )  # fmt: skip
