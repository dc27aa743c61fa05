"""The C allocator keeps the memory a batched solve frees, so that its next solve faults in no new pages."""

import os
import subprocess
import sys

import pytest

from tests.repo import ROOT

# two warm-up solves, then the minor page faults of two more at batch 24 (each iteration frees and
# allocates (24, 100, 100) tensors); prints whether the thresholds were set and the fault count
PROGRAM = """
import resource, torch
from lanechange.allocator import keep_freed_memory
from lanechange.planner import solve
from lanechange.scene import Scene, constant_velocity_prediction, make_straight_scene
kept = keep_freed_memory()
torch.set_num_threads(1)
scene = Scene.stack([make_straight_scene(20.0 + i % 5, neighbors=[(25.0, 0.0, 12.0), (-15.0, 4.0, 24.0)]) for i in range(24)])
pred, u, b = constant_velocity_prediction(scene), torch.zeros(24, 50, 2), torch.tensor([[0.3, 0.5, 0.2]]).expand(24, 3)
for _ in range(2):
    solve(scene, pred, u, b)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(2):
    solve(scene, pred, u, b)
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(keep: str) -> tuple[str, int]:
    env = {**os.environ, "LANECHANGE_KEEP_FREED_MEMORY": keep, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, env=env, cwd=ROOT, check=True).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator only")
def test_a_repeated_batched_solve_faults_in_no_new_pages_once_freed_memory_is_kept():
    kept, faults = _faults("1")
    default_kept, default_faults = _faults("0")  # the opt-out: glibc's own thresholds
    assert (kept, default_kept) == ("True", "False")
    assert default_faults > 2000  # the solve's large temporaries are mapped and faulted in again
    assert faults < default_faults / 20
