"""Scenario config validation and the env's action checks; valid configurations simulate as before."""

import hashlib
import json

import numpy as np
import pytest

from agents import normalize_continuous
from envs import make_env

# sha256 (first 16 hex digits) of the first 15 steps (observations rounded to 1e-5, rewards to 1e-6)
# at a constant zero action, recorded with the code before validation was tightened.
REFERENCE_TRACES = {
    ("slow-leader", 0, "{}"): "0256f11869607951",
    ("slow-leader", 1, "{}"): "0dbe175b1f34eebc",
    ("slow-leader", 2, "{}"): "7206c392786813b4",
    ("slow-leader", 3, "{}"): "bbb9a9d92d9e9e83",
    ("fast-approach", 0, "{}"): "0bad177105895975",
    ("fast-approach", 1, "{}"): "abfaf48b9c734b49",
    ("fast-approach", 2, "{}"): "912352794291a2f5",
    ("fast-approach", 3, "{}"): "2a98e35692cceedd",
    ("dense", 0, "{}"): "e6d056a9df1208b5",
    ("dense", 1, "{}"): "a09f3e41a3191f41",
    ("dense", 2, "{}"): "33b59f451b90d60b",
    ("dense", 3, "{}"): "7ef8280dfd38e011",
    ("stalled", 0, "{}"): "f721f4dd7806aa20",
    ("stalled", 1, "{}"): "00a1f7d649388b9c",
    ("stalled", 2, "{}"): "bdb697fec50c6f3e",
    ("stalled", 3, "{}"): "98b67d3cf0eb84fc",
    ("signal", 0, "{}"): "285b92849b631967",
    ("signal", 1, "{}"): "bf8a56edf1c05f21",
    ("signal", 2, "{}"): "b5319e51b71b6663",
    ("signal", 3, "{}"): "52ca8c63743710b7",
    ("mixed", 0, "{}"): "82017a6e23277873",  # mixed draws slow_leader
    ("mixed", 1, "{}"): "885ae69f3f0bbde9",  # stalled
    ("mixed", 2, "{}"): "8dd6f3eac818e22f",
    ("mixed", 3, "{}"): "e1845a604bacf142",  # fast_approach
    ("mixed", 4, "{}"): "a5610b0aa6564d57",  # dense
    ("mixed", 5, "{}"): "236ff4364d76ff12",
    ("mixed", 12, "{}"): "f28e99fa94f7ea61",  # signal
    ("mixed", 13, "{}"): "766a2d0c9c35b54c",
    ("mixed", 5, '{"lanes_count": 4}'): "aad57b29bd716c60",
    ("mixed", 5, '{"action_type": "discrete"}'): "614a354bfdf3c4b6",
    ("slow-leader", 5, '{"adjacent": "blocked", "ego_lane": 1}'): "f63bb03409e88abb",
    ("signal", 5, '{"signal": {"position": 100.0, "red": 100.0, "green": 10.0}}'): "9e3435bd08ffa7d4",
}


def _trace(name: str, config: dict, seed: int, steps: int = 15) -> str:
    env = make_env(name, config)
    obs, _ = env.reset(seed=seed)
    h = hashlib.sha256(np.round(obs.astype(np.float64), 5).tobytes())
    action = normalize_continuous(env, 0.0, 0.0) if env.config["action_type"] == "continuous" else 1
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(action)
        h.update(np.round(obs.astype(np.float64), 5).tobytes())
        h.update(np.float64(round(reward, 6)).tobytes())
        if terminated or truncated:
            break
    return h.hexdigest()[:16]


@pytest.mark.parametrize(("name", "seed", "config"), list(REFERENCE_TRACES))
def test_valid_configs_simulate_exactly_as_before(name, seed, config):
    assert _trace(name, json.loads(config), seed) == REFERENCE_TRACES[(name, seed, config)]
