#!/usr/bin/env bash
# On a machine with an NVIDIA GPU: the GPU tests and the fit / detect timings at 1280x720.
#
#   bash bench/gpu_check.sh            # uses .venv (made by scripts/setup.sh) or $PYTHON
#
# 1. Checks that torch sees CUDA (the CPU wheel scripts/setup.sh pins does not: on a CUDA machine
#    install a CUDA build of torch 2.13.0 into the environment first, e.g. from PyPI's default
#    Linux wheel, which is built for CUDA).
# 2. Installs the project's `gpu` extra (gsplat; it compiles its CUDA kernels on first use with the
#    machine's nvcc). NO_INSTALL=1 skips this (an environment prepared offline, e.g. from wheels).
# 3. Runs the tests marked `gpu`: gsplat against the torch rasterizer (tests/splat/test_splat_gsplat.py)
#    and Contact-GraspNet's CUDA path against its CPU path (tests/detect/test_detect_cgn_model.py).
#    Without CUDA they skip with a reason; here a skip is an error.
# 4. Prints the cost of one 1280x720 synthetic scene with the paper profile, its whole stage graph, on
#    CUDA (fit with gsplat, all 300 iterations; detection on CUDA), through bench/bench_cost.py, and
#    the rasterizer's timings.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}

"$PY" - <<'EOF'
import sys
import torch
if not torch.cuda.is_available():
    sys.exit(f"gpu_check: torch {torch.__version__} sees no CUDA device: install a CUDA build of torch first")
print(f"gpu_check: torch {torch.__version__}, {torch.cuda.get_device_name(0)}")
EOF

if [ "${NO_INSTALL:-0}" != 1 ]; then
  "$PY" -m pip install -q -e ".[dev,gpu]" --config-settings editable_mode=compat
fi

# Every gpu test must run: a skip (gsplat missing, no CUDA) fails the check.
"$PY" -m pytest -q -m gpu -rs tests/splat/test_splat_gsplat.py tests/detect/test_detect_cgn_model.py \
  | tee /tmp/gpu_check_pytest.txt
if grep -q "skipped" /tmp/gpu_check_pytest.txt; then
  echo "gpu_check: some GPU tests were skipped (see above)" >&2
  exit 1
fi

"$PY" -m bench.bench_cost --sizes 1280x720 --profiles paper --noise on --fit-iterations 0 --workers 1 \
  --threads "$(nproc)" --set splat.device=cuda --set splat.backend=gsplat --set detect.device=cuda
"$PY" -m bench.bench_cost --sizes 1280x720 --profiles paper --noise on --fit-iterations 0 --workers 1 \
  --threads "$(nproc)" --set splat.device=cuda --set splat.backend=torch --set detect.device=cuda
