#!/usr/bin/env bash
# One-call GPU pipeline: collect (random primitives) -> train -> closed-loop evaluation, inside a fixed
# wall-clock budget, everything small written to $OUT (a leased GPU machine returns only that folder).
#
#   OUT=/tmp/out TOT=585 bash scripts/device_pipeline.sh
#
# On a machine without mujoco / mujoco-mjx / trimesh / tensorboardX, put their wheels in .whl/
# (../shared/device/wheels.sh tensorboardX==2.6.5) and they are installed into /tmp/site first, and a
# compilation cache of an earlier session in .xla_carry/ is unpacked (scripts/device_env.sh; PACK=1 writes one). Each
# stage is bounded by `timeout`: collection keeps every shard it finished (the dataset lists only complete
# shards), training keeps its last checkpoint (checkpoint_every), evaluation uses that checkpoint.
#
# Across calls on a machine that stays warm: W under the repository (an ignored path such as runs/device
# is kept there between calls) and STAGES=train,eval in the second call resumes training from W's last
# checkpoint (same STEPS: the LR schedule's length) and evaluates it.
#
# s46's run, the best pick_place so far: call 1 `STAGES=collect,train TC=240 T_TRAIN_END=570 TOT=580
# CEXTRA=--config.p_tool_use=0.9`, call 2 `STAGES=train,eval T_TRAIN_END=310 TOT=592 TASKS=pick_place GR=sparse`,
# both with W=$PWD/runs/device (train_gpu_short.py is its training config).
set -uo pipefail
: "${OUT:?set OUT to the output folder}"
TC=${TC:-240}            # s of collection (the first 2,048-env shard: 130 s on an H100 in s32, over 150 s and 82 s on H200s in s33 and s34;
                         # s44's H200 had not finished it in a 170 s stage with an empty cache: keep TC >= 240 on a fresh machine)
NE=${NE:-2048}           # envs per collection shard
NS=${NS:-40}             # shards asked for (timeout usually stops earlier)
# Training schedule; each empty = the training config's (TCFG below; train_gpu_short.py: 4000, 300, 0, 2500).
STEPS=${STEPS:-}         # training steps (the LR schedule's length)
WU=${WU:-}               # warm-up steps
VE=${VE:-0}              # validation every (0: none; the first compiles its programs for over a minute, and
                         # the run's last step validates too: s41's H100 ran ~80 s past its last step's save,
                         # most likely validating, until T_TRAIN_END)
CE=${CE:-}               # checkpoint every (a timeout's SIGTERM checkpoints the last step anyway, and a machine
                         # taken back loses its disk with them; each save of the 1.35 GB state cost ~2.4 s on the
                         # H200 in s34, 3-4 s on the H100 in s36: 7% of training at CE=1000, ~3% at 2500)
T_TRAIN_END=${T_TRAIN_END:-450}   # s since start by which training is stopped (its first checkpoint comes after the
                                  # state and the first step compile: 150-260 s cold in s42-s43, over 220 s in s44, stopped 241 s
                                  # into training, the first step still compiling, nothing saved; an H100 in s45: 178 s from load to the first step, 39 s warm)
TOT=${TOT:-585}          # s since start by which everything ends (an evaluation's first run compiles for minutes: an H200
                         # in s46 had not finished pick_place Sparse in the 187 s left after training, empty cache; the
                         # next call, partly cached, took 177 s; leave >= 250 s for a first evaluation on a fresh machine)
EP=${EP:-100}            # evaluation episodes per granularity
NENV=${NENV:-100}        # evaluation envs per compiled batch
GR=${GR:-}               # evaluation granularity (default: medium; dense_real where the specs reach 32 x 32)
TASKS=${TASKS:-pick_place}
EL=${EL:-0}              # evaluation episode length in control steps (0: the task's own; evaluations write to
                         # W/eval_<task>, or W/eval_<task>_L<EL> when EL is set, so two lengths keep both results)
PACK=${PACK:-0}          # 1: the compilation cache into $OUT at the end (scripts/device_env.sh), for the next session
PREP=${PREP:-1}          # 1: when this call trains, prepare the evaluation beside the training (below); 0: not
EXTRA=${EXTRA:-}         # extra training overrides
CEXTRA=${CEXTRA:-}       # extra collection overrides, e.g. --config.p_tool_use=0.9 (s43: tool use was 14% of the
                         # data at the default 0.5, and the policy lifted sweeping's held-out brush in 13 of 81 scenes)
# The training config: train_gpu_short.py is the recipe of sessions 40-50 (specs up to 16 x 12, one padded program,
# batch 512, a 4,000-step schedule); experiments/configs/train_gpu.py is the full-range GPU preset (specs up to
# 32 x 32 in four size buckets, batch 128), which the overrides below adapt to a short call.
TCFG=${TCFG:-experiments/configs/train_gpu_short.py}
# Per-device batch size (empty: the config's). With specs up to 16 x 12, 512 ran at ~7,100-7,800 samples/s on an
# H200 in session 37 (9.9% of peak), where 128 had run at ~2,850 on an H100 in s36 (3.6%): at 128 the step is not
# bound by its FLOPs.
BS=${BS:-}
[ -n "$BS" ] && EXTRA="--config.per_device_batch_size=$BS $EXTRA"
[ -n "$STEPS" ] && EXTRA="--config.num_steps=$STEPS $EXTRA"
[ -n "$WU" ] && EXTRA="--config.optim.warmup_steps=$WU $EXTRA"
[ -n "$CE" ] && EXTRA="--config.checkpoint_every=$CE $EXTRA"
# FAST_START=1: one compiled training program (every spec padded to H_max x K_max) and no up-front compile (what
# train_gpu_short.py sets anyway): on the H200 in session 34 this started training in 80 s (data 13.5 s, sampler
# 5.3 s, state 14.9 s from the cache, first step 46.5 s) and then ran ~12 steps/s, while train_gpu.py's four size
# buckets plus initialisation and validation, compiled side by side (config.precompile), had not finished
# compiling after 280 s. The buckets' faster steps pay for their compiles in longer runs; FAST_START=0 keeps the
# config's buckets.
FAST_START=${FAST_START:-1}
[ "$FAST_START" = 1 ] && EXTRA="--config.augment.h_buckets=() --config.augment.k_buckets=() --config.precompile=False $EXTRA"
# Training specs up to H x K (augment.h_max x augment.k_max; empty: the config's, 16 x 12 in train_gpu_short.py and
# 32 x 32 in train_gpu.py). 16x12 covers Sparse (5 x 5) and Medium (8 x 12), not Dense: with one padded program the
# step then counts 12.6 against 52.7 model GFLOP per sample (jaxpr count, session 35). Such a policy is evaluated at
# GR=medium unless GR says otherwise (the evaluator refuses specs beyond its training, so Dense would fail the
# call's last stage).
SPEC_MAX=${SPEC_MAX:-}
if [ -n "$SPEC_MAX" ]; then
  [[ "$SPEC_MAX" =~ ^([0-9]+)x([0-9]+)$ ]] || { echo "SPEC_MAX must be HxK, e.g. 16x12; got '$SPEC_MAX'" >&2; exit 2; }
  EXTRA="--config.augment.h_max=${BASH_REMATCH[1]} --config.augment.k_max=${BASH_REMATCH[2]} $EXTRA"
fi
if [ -z "$GR" ]; then
  if [ "$SPEC_MAX" = 32x32 ] || { [ -z "$SPEC_MAX" ] && [[ "$TCFG" == */train_gpu.py ]]; }; then GR=dense_real; else GR=medium; fi
fi
# The ablate stage (experiments.ablate, experiments/configs/ablate_gpu.py): the variants AVARS on W's data, task ATASK,
# EP episodes per granularity in batches of NENV, until TOT; a variant's training stopped by the timeout resumes in
# the next call (same W, warm machine) and is not evaluated before its schedule's end. Its results come back as
# $OUT/ablate_results.tgz; unpacked here into ARES (an ignored folder, e.g. runs/ablate_results) and carried, they
# make the next session's run skip what is done (no checkpoint needed). AEXTRA: more overrides (--config.x=y).
AVARS=${AVARS:-full,no_spatio_temporal,no_normalized_pe,no_flow_randomization,no_keypoint_noise}
ATASK=${ATASK:-sweeping}
AGR=${AGR:-sparse,medium}   # its granularities (ablate_gpu.py's; Dense is beyond train_gpu_short.py's 16 x 12 specs)
ARES=${ARES:-runs/ablate_results}
AEXTRA=${AEXTRA:-}
# APAR=1: one experiments.ablate process per variant, side by side on the one GPU (memory allocated as needed,
# not preallocated), then the study over all variants, which finds their results stored and writes the table
# (and trains or evaluates whatever a variant's process left undone, in the time left). One process per variant
# overlaps one variant's compiles (host CPUs) with another's training and evaluation (GPU): in turn, a 2-variant
# study of the short recipe would need ~1,100 s (estimated from s53's H100 stage times: two cold train-step
# compiles of ~110 s, two evaluations' compiles of ~200 s), more than a session's calls leave after its collection.
# On a card of less than 100 GiB (an H100) the variants' processes recompute each layer's activations in the
# backward pass (model.remat, the same for every variant): the short recipe's step (batch 512, specs 16 x 12)
# needs 29.3 GiB of temporaries without it and 10.8 GiB with it (XLA's buffer assignment on the CPU, s57), so two
# trainings beside an evaluation's preparation would most likely not fit 80 GB.
APAR=${APAR:-0}
# The compare stage (experiments.compare, paper Table 1): the methods CMETHODS on the tasks CTASKS and settings
# CGRANS, the learned baselines trained with TCFG on W's data; COIL from CCKPT ("train": trained there with the
# same config, the protocol's same budget; or a finished run's checkpoints, e.g. $W/run/checkpoints). Results come
# back as $OUT/compare_results.tgz and are carried in from CRES, as the ablate stage's. With train_gpu_short.py the
# learned methods skip dense_real (beyond their 16 x 12 specs) and the heuristic runs only there.
CMETHODS=${CMETHODS:-ee_path_2d,heuristic_flow,object_flow_2d,coil}
CTASKS=${CTASKS:-pick_place,sweeping}
CGRANS=${CGRANS:-sparse_real,medium_real,dense_real}
CCKPT=${CCKPT:-train}
CRES=${CRES:-runs/compare_results}
CPEXTRA=${CPEXTRA:-}     # more experiments.compare flags, e.g. --train_config.num_steps=2000
W=${W:-/tmp/coil}
STAGES=${STAGES:-collect,train,eval}   # which of collect, train, eval, ablate, compare run (comma-separated)
has() { [[ ",$STAGES," == *",$1,"* ]]; }
py_tuple() { echo "($(sed "s/[^,][^,]*/'&'/g" <<< "$1"),)"; }  # a,b -> ('a','b',): a config tuple override
t0=$(date +%s)
# seconds left until $1 s after the start, at least 1 (`timeout 0` would mean no limit)
left() { local s=$(( $1 - ($(date +%s) - t0) )); echo $(( s > 1 ? s : 1 )); }
mkdir -p "$OUT" "$W"
# The wheels, PYTHONPATH, the compilation cache (COIL_JAX_CACHE, shared with scripts/device_bench.sh: the bench
# call's collection program, the same 2,048-env shape, then serves the pipeline's first shard) and a cache
# carried from an earlier session (.xla_carry/): scripts/device_env.sh.
# shellcheck source=scripts/device_env.sh
source "$(dirname "${BASH_SOURCE[0]}")/device_env.sh"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"
if has collect; then
echo "[$(($(date +%s)-t0))s] collect, overrides: $CEXTRA"
# shellcheck disable=SC2086
timeout -k 10 "$TC" python3 -m experiments.collect --config=experiments/configs/collect_gpu.py \
  --config.num_envs="$NE" --config.num_shards="$NS" --config.out_dir="$W/data" $CEXTRA 2>&1 \
  | tr '\r' '\n' | grep -v '^\s*$' | tail -n 40 > "$OUT/collect.log"
tail -n 8 "$OUT/collect.log"
python3 -m experiments.dataset_summary "$W/data" > "$OUT/summary.txt" 2>&1; tail -n 30 "$OUT/summary.txt"
fi
eval_dir() { local d="$W/eval_$1"; [ "$EL" != 0 ] && d="${d}_L$EL"; echo "$d"; }
eval_args() {  # eval_args TASK: experiments.evaluate's arguments for TASK into the array EVAL_ARGS
  EVAL_ARGS=(-m experiments.evaluate --checkpoint="$W/run/checkpoints" --task="$1" --granularity="$GR"
             --episodes="$EP" --num_envs="$NENV" --episode_length="$EL" --out="$(eval_dir "$1")")
}
# The evaluation's preparation beside the training: once the training's first step has run (or the training
# ended) and the run's config.json exists (its start-up writes it), `evaluate --prepare=all` rolls out the oracle
# into the evaluation's folder and compiles the policy's rollout for the run's architecture into the compilation
# cache (on the CPU's cores and the memory training leaves), so the evaluation after training does neither.
# Session 52's H200 had not finished a cold pick_place evaluation (most likely still compiling) in the 272 s after
# training; s46's in 187 s; prepared, s53's H100 evaluated in 46 s. It waits for the first step because the
# first step's compile beside it ran long: in s53's cold call 1 the preparation, started with config.json, ran
# beside a first-step compile that had not finished after 175 s (107 s in call 2), and the call ended with no
# training step. A training call without the eval stage prepares too, for the next call's evaluation on the
# same warm machine (W and the compilation cache stay): give it that call's TASKS, GR, EL, EP and NENV.
prep_pid=
if [ "$PREP" = 1 ] && has train; then
  rm -f "$W/.train_ended"
  ( for _ in $(seq "$(left "$TOT")"); do
      { grep -q "start-up: first_step took" "$OUT/train.log" 2>/dev/null || [ -f "$W/.train_ended" ]; } && break; sleep 1
    done
    [ -f "$W/run/checkpoints/config.json" ] || { echo "no $W/run/checkpoints/config.json: evaluation not prepared"; exit 0; }
    for task in ${TASKS//,/ }; do
      echo "[$(($(date +%s)-t0))s] prepare the evaluation of $task"
      eval_args "$task"
      XLA_PYTHON_CLIENT_PREALLOCATE=false timeout -k 10 "$(left "$TOT")" python3 "${EVAL_ARGS[@]}" --prepare=all 2>&1 \
        | tr '\r' '\n' | grep -v '^\s*$' | tail -n 30 > "$OUT/prep_$(basename "$(eval_dir "$task")").log"
      tail -n 3 "$OUT/prep_$(basename "$(eval_dir "$task")").log"
    done ) &
  prep_pid=$!
fi
if has train; then
echo "[$(($(date +%s)-t0))s] train, overrides: $EXTRA" | tee "$OUT/train.log"
# shellcheck disable=SC2086
timeout -k 10 "$(left "$T_TRAIN_END")" python3 -m experiments.train --config="$TCFG" \
  --config.data_dir="$W/data" --config.workdir="$W/run" --config.val_every="$VE" \
  --config.progress_bar=False $EXTRA >> "$OUT/train.log" 2>&1
touch "$W/.train_ended"
tail -n 25 "$OUT/train.log"
ls "$W/run/checkpoints" 2>&1 | tee -a "$OUT/train.log"
# the TensorBoard scalars (loss, learning rate, gradient norm, throughput), newest file only
ev=$(ls -t "$W"/run/tb/events.* 2>/dev/null | head -n 1); [ -n "$ev" ] && cp "$ev" "$OUT/"
fi
if [ -n "$prep_pid" ]; then
  echo "[$(($(date +%s)-t0))s] waiting for the evaluation's preparation"; wait "$prep_pid"
fi
has eval && for task in ${TASKS//,/ }; do
  echo "[$(($(date +%s)-t0))s] evaluate $task"
  ed=$(eval_dir "$task"); eval_args "$task"
  timeout -k 10 "$(left "$TOT")" python3 "${EVAL_ARGS[@]}" 2>&1 \
    | tr '\r' '\n' | grep -v '^\s*$' | tail -n 30 > "$OUT/$(basename "$ed").log"
  tail -n 12 "$OUT/$(basename "$ed").log"
  find "$ed" -name '*.json' -size -4M -exec cp {} "$OUT/" \; 2>/dev/null
done
steps_of() { grep -a -E "start-up:|samples/s|^(train|reuse|stored|evaluated?) " "$1"; }
carry_in() {  # carry_in NAME CARRIED: results carried in from CARRIED put where experiments.NAME skips them
  mkdir -p "$W/$1/results"
  ls "$2"/*.json >/dev/null 2>&1 && cp -n "$2"/*.json "$W/$1/results/"
}
study() {  # study NAME CARRIED ARGS...: experiments.NAME (ablate, compare) in W/NAME until TOT, with the results
           # carried in from CARRIED put where it skips them, and every result back as $OUT/NAME_results.tgz
  local name=$1 carried=$2; shift 2
  carry_in "$name" "$carried"
  echo "[$(($(date +%s)-t0))s] $name $* ($(ls "$W/$name/results" | wc -l) results stored)"
  # the whole output also in W/NAME.out, which the ablate stage's preparation (ablate_prep) follows
  timeout -k 10 "$(left "$TOT")" python3 -m "experiments.$name" "$@" 2>&1 | tee "$W/$name.out" \
    | tr '\r' '\n' | grep -v '^\s*$' | tail -n 40 > "$OUT/$name.log"
  tail -n 16 "$OUT/$name.log"
  # every training's start-up phases and logged steps (throughput and the step's host / dispatch / wait split),
  # which the 40-line tail above drops; in the same file (a call brings back at most 8)
  { echo "--- the trainings' start-up and logged steps"; steps_of "$W/$name.out"; } >> "$OUT/$name.log"
  (cd "$W/$name" && tar -czf "$OUT/${name}_results.tgz" results $(ls ablation.* compare.* 2>/dev/null))
}
# The ablate stage's evaluations prepared beside its trainings (PREP=1), as the eval stage's: once a variant's
# training has run its first step, `evaluate --prepare=all` with that variant's config.json compiles its
# evaluation into the compilation cache and rolls out the oracle into W/ablate/oracle_cache, where
# experiments.ablate looks for it (same EP, NENV, seed 0, tracker and episode length: the ablation config's
# defaults). Variants of one architecture (full, no_flow_randomization, no_keypoint_noise) share the programs.
ablate_prep() {
  local out="$W/ablate.out" v wd
  for v in ${AVARS//,/ }; do
    wd="$W/ablate/$v"
    [ "$APAR" = 1 ] && out="$W/ablate_$v.out"  # that variant's own process
    while :; do  # this variant's first training step, or no training for it (stored or reused), or the study's end
      [ -f "$W/.ablate_ended" ] && return 0
      awk -v t="train $wd (" 'index($0, t) == 1 {f = 1} f && /start-up: first_step took/ {ok = 1} END {exit !ok}' \
        "$out" 2>/dev/null && break
      grep -q -e "^stored $v:" -e "^reuse $wd (" "$out" 2>/dev/null && continue 2
      sleep 2
    done
    echo "[$(($(date +%s)-t0))s] prepare the ablation's evaluation of $v ($AGR)" | tee -a "$OUT/prep_ablate.log"
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout -k 10 "$(left "$TOT")" python3 -m experiments.evaluate \
      --checkpoint="$wd/checkpoints" --task="$ATASK" --granularity="$AGR" --episodes="$EP" --num_envs="$NENV" \
      --out="$W/ablate" --prepare=all 2>&1 | tr '\r' '\n' | grep -v '^\s*$' | tail -n 20 > "$W/prep_ablate_$v.log"
    tail -n 2 "$W/prep_ablate_$v.log"; cat "$W/prep_ablate_$v.log" >> "$OUT/prep_ablate.log"
  done
}
aprep_pid=
if has ablate && [ "$PREP" = 1 ]; then rm -f "$W/.ablate_ended" "$W/ablate.out" "$W"/ablate_*.out; ablate_prep & aprep_pid=$!; fi
ablate_args=(--config=experiments/configs/ablate_gpu.py --config.data_dir="$W/data" --config.workdir="$W/ablate"
             --config.task="$ATASK" --config.episodes="$EP" --config.num_envs="$NENV"
             --config.granularities="$(py_tuple "$AGR")")
if has ablate && [ "$APAR" = 1 ]; then
  gpu_mib=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits 2>/dev/null | head -n 1)
  if [ -n "$gpu_mib" ] && [ "$gpu_mib" -lt 102400 ] && [[ "$AEXTRA" != *remat* ]]; then
    echo "a card of $gpu_mib MiB: the variants' trainings with model.remat=True"
    AEXTRA="--config.train.model.remat=True $AEXTRA"
  fi
  carry_in ablate "$ARES"
  apids=()
  for v in ${AVARS//,/ }; do
    echo "[$(($(date +%s)-t0))s] ablate $v, its own process"
    # shellcheck disable=SC2086
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout -k 10 "$(left "$TOT")" python3 -m experiments.ablate \
      "${ablate_args[@]}" --config.variants="('$v',)" $AEXTRA > "$W/ablate_$v.out" 2>&1 &
    apids+=($!)
  done
  wait "${apids[@]}"
  for v in ${AVARS//,/ }; do  # one file for all (a call brings back at most 8)
    last=$(tr '\r' '\n' < "$W/ablate_$v.out" | grep -v '^\s*$' | tail -n 12)
    { echo "=== $v: the last lines"; echo "$last"
      echo "--- $v: start-up and logged steps"; steps_of "$W/ablate_$v.out"; } >> "$OUT/ablate_variants.log"
    tail -n 3 <<< "$last"
  done
fi
# shellcheck disable=SC2086
has ablate && study ablate "$ARES" "${ablate_args[@]}" --config.variants="$(py_tuple "$AVARS")" $AEXTRA
if [ -n "$aprep_pid" ]; then touch "$W/.ablate_ended"; wait "$aprep_pid"; fi
# shellcheck disable=SC2086
has compare && study compare "$CRES" --checkpoint="$CCKPT" --train_config="$TCFG" --train_config.progress_bar=False \
  --data_dir="$W/data" --workdir="$W/compare" --episodes="$EP" --num_envs="$NENV" --tasks="$CTASKS" \
  --granularities="$CGRANS" --methods="$CMETHODS" $CPEXTRA
# PACK=1: the compilation cache into $OUT as parts for the next session's .xla_carry/ (scripts/device_env.sh); 2-3
# of the 8 files a call brings back, so give it the session's last call
[ "$PACK" = 1 ] && xla_pack "$OUT"
echo "[$(($(date +%s)-t0))s] done"
