import os

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import pytest  # noqa: E402

# A tiny expert dataset (4 short episodes, 2 shards: seeds 50-51 train, 52-53 val), made once per
# test session by the project's own datagen, and the quick training arguments used on it.
TINY_DATAGEN_ARGS = [
    "--scenario",
    "slow-leader",
    "--episodes",
    "4",
    "--seed",
    "50",
    "--episodes-per-shard",
    "2",
    "--val-fraction",
    "0.5",
    "--scenario-config",
    '{"duration": 8.0}',
]
QUICK_TRAIN_ARGS = ["--config", "tiny", "--batch-size", "8", "--max-train-batches", "2", "--max-val-batches", "1", "--threads", "1"]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from lanechange import datagen

    out = tmp_path_factory.mktemp("synth")
    assert datagen.main([*TINY_DATAGEN_ARGS, "--out", str(out)]) == 0
    return out
