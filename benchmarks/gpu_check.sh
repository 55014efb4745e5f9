#!/usr/bin/env bash
# The GPU check, for the day a device is lent: at most about 8 minutes on one H100, one run.
#   bash benchmarks/gpu_check.sh            (from the clone; no install: PYTHONPATH=src)
# It prints, in order:
#   1. bf16 training and inference throughput at paper scale (convitac_small, 224 px, 2+2 frames),
#      with and without CEC, its share of the measured matmul peak and the ratio to the bare
#      reference model (benchmarks/bench_paper_scale.py --sections speed);
#   2. batch-1 inference latency under PyTorch (fp32, bf16) and ONNX Runtime (the CUDA provider
#      where the installed onnxruntime has it; the table names the provider that ran)
#      (benchmarks/gpu_latency.py);
#   3. the DDP equivalence test (2 processes against 1, per-step loss and final weights): on one
#      GPU NCCL refuses two ranks on the same device, so it runs with gloo on the host's cores.
# Each step has its own time limit; a failed step is reported and the next one runs.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
PY=${PYTHON:-python3}
LOG=${OUT:-/tmp}/gpu_check.log
status=0
exec > >(tee "$LOG") 2>&1
step() {  # step SECONDS TITLE COMMAND...
    local limit=$1 title=$2; shift 2
    echo; echo "## $title"; echo
    local t0=$SECONDS
    timeout "$limit" "$@"; local rc=$?
    echo; echo "($title: exit $rc, $((SECONDS - t0)) s)"
    [ "$rc" -eq 0 ] || status=1
}
date -u +"%Y-%m-%d %H:%M UTC"; git rev-parse --short HEAD 2>/dev/null || true
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv || true
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name())"
step 270 "1. paper scale, bf16: throughput, share of peak, against the bare reference" \
    "$PY" benchmarks/bench_paper_scale.py --sections speed --precision bf16 --batch 32 --device cuda
step 120 "2. batch-1 inference latency: PyTorch against ONNX Runtime" \
    "$PY" benchmarks/gpu_latency.py --device cuda
step 120 "3. DDP equivalence, 2 gloo processes against 1" \
    "$PY" -m pytest -q -p no:cacheprovider tests/engine/test_distributed.py -k "parity" -s
echo; echo "gpu check: $([ $status -eq 0 ] && echo 'every step passed' || echo 'a step failed (above)')"
exit $status
