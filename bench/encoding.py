"""Hash-encoding throughput: forward + backward point-evaluations per second, per backend.

    python bench/encoding.py [--points 65536] [--table-log2 19] [--levels 16] [--json out.json]

Each backend runs the same points and table; the table prints points/s and the ratio to the
pure-PyTorch reference measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from neuralsurf.encoding.cpp import hash_encode_cpu, load_extension
from neuralsurf.encoding.hashgrid import HashGrid, HashGridConfig, hash_encode


def bench(fn, grid: HashGrid, x: torch.Tensor, repeats: int) -> float:
    grad = torch.randn(x.shape[0], grid.out_dim)
    for _ in range(2):  # warm-up
        fn(x, grid.table, grid.resolutions, grid.dense, None).backward(grad)
    times = []
    for _ in range(repeats):
        grid.table.grad = None
        t0 = time.perf_counter()
        fn(x, grid.table, grid.resolutions, grid.dense, None).backward(grad)
        times.append(time.perf_counter() - t0)
    return x.shape[0] / sorted(times)[len(times) // 2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--points", type=int, default=65536)
    p.add_argument("--table-log2", type=int, nargs="+", default=[19])
    p.add_argument("--levels", type=int, default=16)
    p.add_argument("--features", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json")
    args = p.parse_args()
    torch.manual_seed(0)
    x = torch.rand(args.points, 3)
    backends = {"torch": hash_encode}
    if load_extension() is not None:
        backends["cpp"] = hash_encode_cpu
    results = {}
    print(f"{'backend':8s} {'table':>6s} {'levels':>6s} {'points/s':>12s} {'vs torch':>9s}")
    for t in args.table_log2:
        grid = HashGrid(HashGridConfig(args.levels, args.features, t, 16, 2048))
        ref = None
        for name, fn in backends.items():
            pps = bench(fn, grid, x, args.repeats)
            ref = ref or pps
            key = name if len(args.table_log2) == 1 else f"{name}@{t}"
            results[key] = {
                "points_per_s": pps,
                "table_log2": t,
                "levels": args.levels,
                "features": args.features,
                "threads": torch.get_num_threads(),
            }
            print(f"{name:8s} {t:6d} {args.levels:6d} {pps:12.0f} {pps / ref:8.1f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
