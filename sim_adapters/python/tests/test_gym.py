"""BridgeEnv against a real adapter process."""

from __future__ import annotations

import numpy as np
from gymnasium.utils.env_checker import check_env

from conftest import HEIGHT, WIDTH, start, stop
from equibridge_adapters.gym import BridgeEnv


def test_bridge_env_passes_check_env() -> None:
    h = start("highway")
    try:
        env = BridgeEnv(h.sim_id, prefix=h.prefix, session=h.session, max_steps=20)
        assert env.observation_space.shape == (3, HEIGHT, WIDTH, 3)
        check_env(env, skip_render_check=True)
        obs, info = env.reset(seed=1)
        total, steps, truncated = 0.0, 0, False
        while not truncated:
            obs, r, terminated, truncated, info = env.step(env.action_space.sample() * 0.1)
            assert obs.dtype == np.uint8 and r <= 0
            total += r
            steps += 1
            if terminated:
                break
        assert steps <= 20
        env.close()
        # Dict observations.
        env = BridgeEnv(h.sim_id, prefix=h.prefix, session=h.session, max_steps=5, observation="dict")
        obs, _ = env.reset(seed=2)
        assert set(obs) == {"left", "center", "right"}
        env.close()
    finally:
        stop(h)
