"""The training process's malloc settings: freed memory is reused instead of faulted in again."""

import platform
import subprocess
import sys

import pytest

SCRIPT = """
import resource, sys
import torch
from dqpipe.learn.allocator import reuse_freed_memory
if sys.argv[1] == "tuned":
    assert reuse_freed_memory()
x = torch.randint(0, 256, (256, 84, 84, 6), dtype=torch.uint8)
def update():  # an update's pattern: a batch's images in bf16 (22 MB), then freed
    y = x.to(torch.bfloat16)
    return float(y[0, 0, 0, 0])
update()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    update()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_repeated_updates_reuse_their_memory_instead_of_faulting_it_in():
    faults = {}
    for mode in ("default", "tuned"):
        out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, timeout=120, check=True)
        faults[mode] = int(out.stdout.strip())
    # 20 × 22 MB of fresh pages would be ~110 000 faults; reused memory faults (almost) never.
    assert faults["tuned"] < 1000 < faults["default"], faults
