#!/usr/bin/env bash
# Sourced by scripts/device_pipeline.sh and scripts/device_bench.sh on the leased GPU machine, from the
# repository root: installs the carried wheels, points PYTHONPATH and the compilation cache (COIL_JAX_CACHE) at
# them, and unpacks a compilation cache carried from an earlier session.
#
# Wheels (../shared/device/wheels.sh; a call carries 64 MiB in all): .whl/ holds what the pipeline and the
# benchmarks import (mujoco, mujoco-mjx, trimesh, ml-collections, tensorboardX, websockets, glfw; 35 MB),
# .whl_test/ what only the IK tests and the renderer need (mink, daqp, qpsolvers, PyOpenGL; mujoco imports
# without PyOpenGL): carry it only for those.
#
# The compilation cache across sessions: a machine starts bare, and a cold call compiles for minutes (s53's
# H100: the collector's first shard ~170 s, the training state 109 s, its first step over 175 s, the
# evaluation's preparation 290 s). A call with PACK=1 (device_pipeline.sh) writes the cache into $OUT as xz parts
# of at most 15 MiB (`xla_pack`; s53: 37 MB -> 25 MB); put them in .xla_carry/ here and carry it: the next machine
# unpacks them before anything compiles. XLA's cache key holds the program, the jax version and the device kind,
# so entries of another card (H100 / H200) or other code miss, and cost only the carry.
wheels=$(ls .whl/*.whl .whl_test/*.whl 2>/dev/null)  # either folder may be missing
if [ -n "$wheels" ]; then
  # shellcheck disable=SC2086
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $wheels || exit 1
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
# One compilation cache for every script, under the repository (an ignored path the machine keeps between calls
# while it stays warm).
export PYTHONUNBUFFERED=1 COIL_JAX_CACHE=${COIL_JAX_CACHE:-$PWD/runs/xla}
mkdir -p "$COIL_JAX_CACHE"
programs() { find "$COIL_JAX_CACHE" -maxdepth 1 -name '*-cache' | wc -l; }
# only where an NVIDIA GPU is (the carried programs are GPU programs: a CPU run of these scripts would only store them)
if nvidia-smi -L >/dev/null 2>&1 && ls .xla_carry/xla_cache.tar.xz.part_* >/dev/null 2>&1 \
   && [ ! -f "$COIL_JAX_CACHE/.unpacked" ]; then
  before=$(programs)
  cat .xla_carry/xla_cache.tar.xz.part_* | xz -d | tar -x --strip-components=1 --skip-old-files -C "$COIL_JAX_CACHE" \
    && touch "$COIL_JAX_CACHE/.unpacked" \
    && echo "compilation cache: $(( $(programs) - before )) programs unpacked from .xla_carry ($(programs) in $COIL_JAX_CACHE)"
fi
xla_pack() {  # xla_pack DIR: the compilation cache as xz parts of <= 15 MiB in DIR (each part a file that comes back)
  tar -C "$(dirname "$COIL_JAX_CACHE")" --exclude=.unpacked -cf - "$(basename "$COIL_JAX_CACHE")" | xz -T0 -6 \
    | split -b 15M - "$1/xla_cache.tar.xz.part_"
  ls -l "$1"/xla_cache.tar.xz.part_*
}
