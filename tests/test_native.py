"""The CPU extension beyond the hash grid: denormals flushed in every compute thread."""

import subprocess
import sys

from neuralsurf.native import load_extension

CHILD = """
import torch
torch.set_num_threads(2)
x = torch.full((1 << 22,), 1e-39)  # a float32 denormal
(x * 1.0).sum()  # the intra-op threads exist before anything is flushed
torch.set_flush_denormal(True)  # PyTorch's own switch: the calling thread only
main_only = int(((x * 1.0) != 0).sum())
from neuralsurf.native import flush_denormals
assert flush_denormals()
everywhere = int(((x * 1.0) != 0).sum())
print(main_only, everywhere)
"""


def test_denormals_are_flushed_in_every_intra_op_thread():
    """Softplus(beta=100) makes denormals, 10-100x slower on x86; a product read as zero (DAZ)
    in all 2^22 elements, split across two threads, shows every thread has the flag."""
    assert load_extension() is not None
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    main_only, everywhere = map(int, out.stdout.split())
    assert everywhere == 0
    assert main_only > 0  # what torch.set_flush_denormal leaves: the other thread's half


FAULTS = """
import resource, sys, torch
from neuralsurf.native import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
rounds = []
for _ in range(30):  # a step's large temporary (64 MiB), allocated, touched and freed
    start = faults()
    torch.empty(1 << 24).fill_(1.0)
    rounds.append(faults() - start)
print(*rounds)
"""


def test_kept_memory_serves_large_temporaries_without_page_faults():
    """glibc maps a large block afresh each time (a 64 MiB tensor: 16k page faults); kept
    freed memory serves the next ones from pages already mapped, once glibc has settled
    where it places the block (a few rounds)."""
    rounds = {}
    for mode in ("default", "keep"):
        out = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        rounds[mode] = [int(n) for n in out.stdout.split()]
    pages = (1 << 24) * 4 // 4096
    assert all(n > pages // 2 for n in rounds["default"][-10:]), rounds
    assert sum(rounds["keep"][-10:]) < pages // 4, rounds
