#!/usr/bin/env bash
# GPU check: build with --features cuda, then print the paper preset's rollout
# latency/throughput and training throughput on GPU 0 (`bench perf --device cuda`), the run
# itself bounded to 10 minutes. Needs the CUDA toolkit (nvcc) and an NVIDIA GPU. Record the
# printed table in docs/performance.md (section GPU) with the card's name.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v nvcc >/dev/null || { echo "gpu-check: nvcc not found; install the CUDA toolkit" >&2; exit 1; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
cargo build --release --features cuda
timeout 600 target/release/phaseshift bench perf --device cuda --presets paper --runs 10 --no-torch
