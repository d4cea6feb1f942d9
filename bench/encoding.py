"""Hash-encoding throughput: forward + backward point-evaluations per second, per backend.

    python bench/encoding.py [--points 65536] [--table-log2 19] [--levels 16] [--json out.json]
        [--peak-gbps 3350] [--compile]

Each backend runs the same points and table: ``torch`` (the reference) and ``cpp`` on CPU and,
where CUDA is available, ``torch-cuda`` (the reference on the GPU) and ``triton``. With
``--compile``, also ``torch.compile`` of the reference (``compile``, ``compile-cuda``; the
compilation happens in the warm-up and is reported, not timed). The table
prints points/s, the ratio to the reference on the same device measured in the same run, and
the memory bandwidth the timing implies: the bytes one forward + backward point-evaluation
touches (:func:`bytes_per_point`) times points/s, and for GPU rows that as a fraction of
``--peak-gbps`` (default: an H100 SXM's 3350 GB/s).
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import torch

from neuralsurf.encoding.cpp import hash_encode_cpu, load_extension
from neuralsurf.encoding.hashgrid import HashGrid, HashGridConfig, hash_encode
from neuralsurf.encoding.triton import hash_encode_triton, load_kernels


def bytes_per_point(levels: int, features: int, table_rows: int, points: int) -> float:
    """Nominal memory traffic of one forward + backward point-evaluation, every access counted
    once as if no cache held it (coarse levels do stay in cache, so a fused kernel can pass
    100% of the peak): per level, forward gathers 8 corner rows and writes the output row,
    backward reads the output gradient and does a read-modify-write of 8 rows of the table
    gradient; both passes read the point; and the table gradient's zero-fill, shared by the
    batch (``table_rows``: the rows of all levels)."""
    row = 4 * features
    per_level = 8 * row + row + row + 2 * 8 * row
    return 2 * 12 + levels * per_level + table_rows * row / points


def bench(fn, grid: HashGrid, x: torch.Tensor, repeats: int) -> tuple[float, float]:
    """Median forward + backward points/s of ``fn`` on x's device, and the seconds its two
    warm-up calls took (compilation, for compiled backends)."""
    grad = torch.randn(x.shape[0], grid.out_dim, device=x.device)

    def step():
        fn(x, grid.table, grid.resolutions, grid.dense, grid.offsets, None).backward(grad)
        if x.is_cuda:
            torch.cuda.synchronize()

    t0 = time.perf_counter()
    for _ in range(2):  # warm-up (and Triton's or torch.compile's compilation)
        step()
    warmup = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        grid.table.grad = None
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return x.shape[0] / sorted(times)[len(times) // 2], warmup


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--points", type=int, default=65536)
    p.add_argument("--table-log2", type=int, nargs="+", default=[19])
    p.add_argument("--levels", type=int, default=16)
    p.add_argument("--features", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--peak-gbps", type=float, default=3350.0)
    p.add_argument("--compile", action="store_true", help="also time torch.compile(reference)")
    p.add_argument("--json")
    args = p.parse_args()
    torch.manual_seed(0)
    x = torch.rand(args.points, 3)
    backends = [("torch", hash_encode, "cpu")]
    if load_extension() is not None:
        backends.append(("cpp", hash_encode_cpu, "cpu"))
    if args.compile:
        backends.append(("compile", torch.compile(hash_encode, dynamic=False), "cpu"))
    if torch.cuda.is_available():
        backends.append(("torch-cuda", hash_encode, "cuda"))
        if load_kernels("cuda") is not None:
            backends.append(("triton", hash_encode_triton, "cuda"))
        if args.compile:
            backends.append(("compile-cuda", torch.compile(hash_encode, dynamic=False), "cuda"))
    results = {}
    print(
        f"{'backend':10s} {'table':>6s} {'levels':>6s} {'points/s':>12s} {'vs torch':>9s} "
        f"{'GB/s':>8s} {'of peak':>8s} {'warm-up s':>9s}"
    )
    for t in args.table_log2:
        grid_cpu = HashGrid(HashGridConfig(args.levels, args.features, t, 16, 2048))
        traffic = bytes_per_point(args.levels, args.features, sum(grid_cpu.rows), args.points)
        ref: dict[str, float] = {}
        for name, fn, device in backends:
            grid = copy.deepcopy(grid_cpu).to(device)
            pps, warmup = bench(fn, grid, x.to(device), args.repeats)
            ref.setdefault(device, pps)  # the reference runs first on each device
            gbps = pps * traffic / 1e9
            key = name if len(args.table_log2) == 1 else f"{name}@{t}"
            results[key] = {
                "points_per_s": pps,
                "table_log2": t,
                "levels": args.levels,
                "features": args.features,
                "device": torch.cuda.get_device_name() if device == "cuda" else "cpu",
                "threads": torch.get_num_threads(),
                "bytes_per_point": traffic,
                "gbps": gbps,
                "warmup_s": warmup,
            }
            peak = f"{gbps / args.peak_gbps:8.1%}" if device == "cuda" else f"{'-':>8s}"
            print(
                f"{name:10s} {t:6d} {args.levels:6d} {pps:12.0f} {pps / ref[device]:8.1f}x "
                f"{gbps:8.2f} {peak} {warmup:9.1f}"
            )
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    print(
        "GB/s: points/s x the nominal bytes of a forward + backward point-evaluation (no cache "
        f"reuse, see bytes_per_point); 'of peak' against --peak-gbps {args.peak_gbps:.0f}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
