#!/usr/bin/env bash
# Reproduce the committed CPU results (run from the repository root, machine otherwise idle).
set -euo pipefail
out=benchmarks/results
# one intra-op thread: on a machine shared with other jobs, 2 OpenMP threads on 2 cores stall
# each other (timings varied 40x in a 2-thread run); set THREADS=0 for the torch default.
THREADS=${THREADS:-1}
# the paper's protocol: 5 warm-ups, 20 repeats
python benchmarks/runtime.py --threads "$THREADS" --warmup 5 --repeats 20 --json $out/runtime_cpu.json --markdown $out/runtime_cpu.md
python benchmarks/runtime.py --threads "$THREADS" --warmup 5 --repeats 20 --malloc default \
    --json $out/runtime_cpu_default_malloc.json --markdown $out/runtime_cpu_default_malloc.md
python benchmarks/reuse.py --threads "$THREADS" --json $out/reuse_cpu.json --markdown $out/reuse_cpu.md
python benchmarks/limit.py --threads "$THREADS" --json $out/limit_cpu.json --markdown $out/limit_cpu.md
# the same with glibc's default malloc thresholds (what a process gets without uq4r.malloc)
python benchmarks/limit.py --threads "$THREADS" --malloc default --no-profile \
    --json $out/limit_cpu_default_malloc.json --markdown $out/limit_cpu_default_malloc.md
# the paper's decoder width (256, 8 heads) on the tiny backbone: the decoder's FLOP/s depends on its width
python benchmarks/limit.py --threads "$THREADS" --override model.dim=256 --override model.decoder.num_heads=8 \
    --json $out/limit_cpu_dim256.json --markdown $out/limit_cpu_dim256.md
