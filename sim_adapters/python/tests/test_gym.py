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
        steps, interventions, terminated, truncated = 0, 0, False, False
        while not (terminated or truncated):
            obs, r, terminated, truncated, info = env.step(env.action_space.sample() * 0.1)
            steps += 1
            assert obs.dtype == np.uint8 and obs.shape == env.observation_space.shape
            assert info["step"] == steps, info
            # The reward is the step's own cross-track error (bundle state), negated.
            assert r == -abs(info["state"]["cross_track_error"]), (r, info["state"])
            # Terminated exactly on a new intervention, truncated only at the episode's end.
            assert terminated == (info["state"]["interventions"] > interventions), info["state"]
            interventions = info["state"]["interventions"]
        assert steps == 20 or terminated, steps
        env.close()
        # Dict observations.
        env = BridgeEnv(h.sim_id, prefix=h.prefix, session=h.session, max_steps=5, observation="dict")
        obs, _ = env.reset(seed=2)
        assert set(obs) == {"left", "center", "right"}
        env.close()
    finally:
        stop(h)
