#!/usr/bin/env bash
# GPU checks for a machine with CUDA; about 4 minutes on one H100 (a minute of it building the
# C++ CPU kernel that the encoding benchmark compares against, on a fresh machine).
#   1. tests/triton_parity.py --device cuda: the Triton kernels compiled (not interpreted) and
#      compared with the reference on CUDA tensors, the same cases CI runs in the interpreter;
#   2. bench/encoding.py: forward + backward points/s of every backend (CPU and CUDA), F = 2 at
#      table sizes 2^19 and 2^22, F = 8 (official Neuralangelo) at 2^22, with the bandwidth the
#      Triton timing implies as a fraction of an H100's peak;
#   3. bench/train_step.py: a neuralangelo-fast training step on CUDA with the default backend
#      (auto, which takes the Triton kernel there), with the colour MLP in bf16
#      (model.color.precision; bench/precision.py measured its colour error), and with the
#      pure-PyTorch reference.
# Run from anywhere with torch and triton installed; results go to $OUT (default: a new
# temporary folder).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-$(mktemp -d)}
mkdir -p "$OUT"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
unset TRITON_INTERPRET

failed=()
step() {  # step NAME LIMIT_S COMMAND...: run, keep its output in $OUT/NAME.txt, time it
    local name=$1 limit=$2 rc=0
    shift 2
    local t0=$SECONDS
    echo "== $name: $*"
    timeout "$limit" "$@" 2>&1 | tee "$OUT/$name.txt" || rc=$?
    echo "== $name: exit $rc after $((SECONDS - t0)) s"
    if [ "$rc" -ne 0 ]; then failed+=("$name"); fi
}

python -c "import torch, triton; assert torch.cuda.is_available(), 'no CUDA device'; \
print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name())"
step triton_parity_gpu 180 python tests/triton_parity.py --device cuda
step encoding_gpu 240 python bench/encoding.py --points 262144 --repeats 3 --table-log2 19 22 \
    --json "$OUT/encoding_gpu.json"
step encoding_gpu_f8 150 python bench/encoding.py --points 262144 --repeats 3 --features 8 \
    --table-log2 22 --json "$OUT/encoding_gpu_f8.json"
step train_step_gpu 180 python bench/train_step.py --preset neuralangelo-fast --set device=cuda \
    --json "$OUT/train_step_gpu.json"
step train_step_gpu_bf16 180 python bench/train_step.py --preset neuralangelo-fast \
    --set device=cuda --set model.color.precision=bf16 --json "$OUT/train_step_gpu_bf16.json"
step train_step_gpu_torch 180 python bench/train_step.py --preset neuralangelo-fast \
    --set device=cuda --set model.sdf.grid.backend=torch --json "$OUT/train_step_gpu_torch.json"
if [ ${#failed[@]} -ne 0 ]; then
    echo "failed: ${failed[*]}"
    exit 1
fi
echo "all GPU checks passed; results in $OUT"
