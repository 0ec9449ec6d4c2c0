#!/usr/bin/env bash
# The collection and training benchmarks on a GPU in one call, results as JSON in $OUT
# (wheels and compilation cache: scripts/device_env.sh).
#
#   OUT=/tmp/out TCB=400 TT=250 bash scripts/device_bench.sh      # TT=0 skips the training benchmark
#   OUT=/tmp/out TCB=0 TT=0 TCOMP=300 bash scripts/device_bench.sh   # only bench_compile
#   OUT=/tmp/out TCB=0 TT=0 TEVAL=400 bash scripts/device_bench.sh   # only bench_eval_compile
set -uo pipefail
: "${OUT:?set OUT to the output folder}"
TCB=${TCB:-400}   # s for bench_collect (2048 envs, collect_gpu.py; the s32 H100 call took 272 s with LOOP=0)
LOOP=${LOOP:-2}   # shards timed through the collection loop, one ahead and one at a time (writing included); 0 skips
TT=${TT:-250}     # s for bench_train (the gpu preset; default row against lax convolutions + cuDNN attention)
TCOMP=${TCOMP:-0} # s for bench_compile (gpu preset: the initialisation, then 2 padded steps in turn + 2 side by side, ~5 x 47 s on an H200); 0 skips
TEVAL=${TEVAL:-0} # s for bench_eval_compile (the evaluation's policy rollout, unrolled and rolled; ~3 min on the CPU); 0 skips
# bench_train's rows; e.g. TRAIN_ARGS="--no-default --skip-infer --variant 'padded:augment.h_buckets=();...'"
TRAIN_ARGS=${TRAIN_ARGS:-"--variant 'lax_cudnn:model.unet_conv_impl=lax;model.attention_impl=cudnn'"}
mkdir -p "$OUT"
# shellcheck source=scripts/device_env.sh
source "$(dirname "${BASH_SOURCE[0]}")/device_env.sh"  # the wheels, PYTHONPATH, the compilation cache (and one carried in .xla_carry/)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1; cat "$OUT/gpu.txt"
if [ "$TCB" -gt 0 ]; then
  timeout "$TCB" python3 -m benchmarks.bench_collect --batch-sizes=2048 --config=experiments/configs/collect_gpu.py \
    --loop-shards="$LOOP" --out="$OUT/bench_collect.json" 2>&1 | tr '\r' '\n' | grep -v '^\s*$' | tail -n 40 > "$OUT/bench_collect.log"
  tail -n 20 "$OUT/bench_collect.log"
fi
if [ "$TT" -gt 0 ]; then
  eval timeout "$TT" python3 -m benchmarks.bench_train --preset=gpu "$TRAIN_ARGS" \
    --out="$OUT/bench_train.json" 2>&1 | tail -n 60 > "$OUT/bench_train.log"
  tail -n 30 "$OUT/bench_train.log"
fi
if [ "$TEVAL" -gt 0 ]; then
  timeout "$TEVAL" python3 -m benchmarks.bench_eval_compile --out="$OUT/bench_eval_compile.json" 2>&1 \
    | grep -v -i "warp" | tail -n 12 > "$OUT/bench_eval_compile.log"
  cat "$OUT/bench_eval_compile.log"
fi
if [ "$TCOMP" -gt 0 ]; then
  timeout "$TCOMP" python3 -m benchmarks.bench_compile --preset=gpu --programs=2 --out="$OUT/bench_compile.json" 2>&1 \
    | grep -v -i "warp" | tail -n 20 > "$OUT/bench_compile.log"
  cat "$OUT/bench_compile.log"
fi
