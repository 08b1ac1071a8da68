#!/usr/bin/env bash
# One prepared GPU check (issue 18 item 6), sized for 10 minutes on one H100-class card:
# installs the CUDA build of the JAX version qlearn pins (from PyPI, or from a folder of
# wheels with WHEELS=DIR on a machine without network), checks that JAX sees the GPU,
# then runs benchmarks/gpu.py (CartPole with 1, 64 and 1024 vmapped seeds, the Nature-CNN
# update at batch 32 and 256, PQN on MinAtar), printing JSON lines.
#
#   bash benchmarks/gpu.sh                 # PYTHON=python3 by default
#   WHEELS=.whl bash benchmarks/gpu.sh     # offline: wheels of jax[cuda12] in .whl
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c "import qlearn" 2>/dev/null || "$PY" -m pip install -q -e .
version=$("$PY" -c "import jax; print(jax.__version__)")
if ! "$PY" -c "import jax, sys; sys.exit(jax.default_backend() != 'gpu')" 2>/dev/null; then
  if [ -n "${WHEELS:-}" ]; then
    "$PY" -m pip install -q --no-index --find-links "$WHEELS" "jax[cuda12]==$version"
  else
    "$PY" -m pip install -q "jax[cuda12]==$version"
  fi
fi
"$PY" -c "import jax, sys; print(jax.devices()); sys.exit(jax.default_backend() != 'gpu')" \
  || { echo "gpu.sh: JAX $version sees no GPU" >&2; exit 1; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
timeout 540 "$PY" benchmarks/gpu.py "$@"
