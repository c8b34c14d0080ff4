#!/usr/bin/env bash
# Reproduce the committed CPU results (run from the repository root). The runtime sweep uses
# 2 warm-ups and 5 repeats instead of the paper's 5 / 20 to fit a shared 2-core machine.
set -euo pipefail
out=benchmarks/results
# one intra-op thread: on a machine shared with other jobs, 2 OpenMP threads on 2 cores stall
# each other (timings varied 40x in a 2-thread run); set THREADS=0 for the torch default.
THREADS=${THREADS:-1}
python benchmarks/runtime.py --threads "$THREADS" --warmup 2 --repeats 5 --json $out/runtime_cpu.json --markdown $out/runtime_cpu.md
python benchmarks/reuse.py --threads "$THREADS" --json $out/reuse_cpu.json --markdown $out/reuse_cpu.md
python benchmarks/limit.py --threads "$THREADS" --json $out/limit_cpu.json --markdown $out/limit_cpu.md
# the paper's decoder width (256, 8 heads) on the tiny backbone: the decoder's FLOP/s depends on its width
python benchmarks/limit.py --threads "$THREADS" --override model.dim=256 --override model.decoder.num_heads=8 \
    --json $out/limit_cpu_dim256.json --markdown $out/limit_cpu_dim256.md
