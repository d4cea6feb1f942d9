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
