#!/usr/bin/env bash
# The GPU measurements still pending (BENCHMARKS.md, "Pending GPU runs"), one device call each,
# each under 10 minutes. Run from the repository root on the GPU machine, with the wheels of
# `bash ../shared/hooks/device-wheels.sh tensorboardX` installed and $OUT set:
#
#     bash experiments/gpu_calls.sh canteen      # issue 9: canteen, eirm, 3 seeds, + a GIF
#     bash experiments/gpu_calls.sh multiscene   # issue 11: office+canteen, then maze zero-shot
#     bash experiments/gpu_calls.sh multiscene_ckpts  # issue 11: the maze recipe, 2 seeds, every checkpoint
#     bash experiments/gpu_calls.sh corridors    # issue 11: eirm on corridors (experiments/) + canteen, mazes
#     bash experiments/gpu_calls.sh mbpo         # issue 9: mbpo, 3 seeds, two real/virtual mixes
#     bash experiments/gpu_calls.sh camera       # issue 12: the camera, each method isolated
#     bash experiments/gpu_calls.sh bench        # issue 12: env step, learner (act: session 5)
#     bash experiments/gpu_calls.sh camera_env   # issue 12: the cameras and the env at 4,096 envs
#     bash experiments/gpu_calls.sh learner_sweep  # issue 12: cameras, env step, learner sweep, profiles
#     bash experiments/gpu_calls.sh seeds_sweep    # issue 12: the learner, seeds' convolutions both ways
#     bash experiments/gpu_calls.sh short12        # issue 12: learner_sweep cut to about 6 minutes
#     bash experiments/gpu_calls.sh h100_rows      # issue 12: short12 without the learner (4 min)
#     bash experiments/gpu_calls.sh h100_min       # issue 12: the H100's camera rows, else the batch-32 learner
#     bash experiments/gpu_calls.sh camera_sweep   # issue 12: camera and env step against envs
#     bash experiments/gpu_calls.sh scenes_sweep   # issue 12: the three cameras on every scene
#     bash experiments/gpu_calls.sh learner      # issue 12: the learner, fused critics against before
#     bash experiments/gpu_calls.sh close12      # issue 12: the learner profiled, the rows session 31 missed
#     bash experiments/gpu_calls.sh augment      # issue 12: the learner's image input, before and after
#     bash experiments/gpu_calls.sh scaling      # issue 12: env steps/s and frames/s against envs
#     bash experiments/gpu_calls.sh quick        # issue 12: the camera and the act step only
#     bash experiments/gpu_calls.sh fused        # issue 12: the fused Pallas camera, tested, timed
#     bash experiments/gpu_calls.sh fused_rows   # issue 12: the fused camera's and env step's rows only
#     bash experiments/gpu_calls.sh repro        # issue 11: the office reproduction, one call
#     bash experiments/gpu_calls.sh repro_a      # issue 11: the office reproduction, part 1
#     bash experiments/gpu_calls.sh repro_b      # issue 11: part 2 (carry .repro/), + a GIF
#
# Everything goes under $OUT in at most 8 files (the device returns no more): gpu.txt (card,
# commit), log.txt, runs.tar.gz or the benchmarks' JSON, and a GIF.
set -u
OUT=${OUT:?set OUT}
export PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; git log -1 --format=%H 2>/dev/null
  python3 -c "import jax; print(jax.__version__, jax.devices())"; date -u; } > "$OUT/gpu.txt" 2>&1
# A warm machine keeps the last call's scratch: its run directories (which the train command
# refuses to overwrite, session 31) and the row files that merge_rows merges whole into this
# call's JSON. Every call starts without them (what a call keeps comes back in its $OUT, and
# repro_b takes part 1 from the carried .repro/); the compilation cache stays.
rm -rf /tmp/w /tmp/fr /tmp/bt /tmp/sc /tmp/old

# `timeout` that says so in the log when its box runs out (a silent cut lost session 31's
# 8,192-env env-step row): $1 the box (s), then the command; its exit status is kept
boxed() {
  timeout "$@"
  local rc=$?
  if [ $rc -eq 124 ] || [ $rc -eq 137 ]; then
    echo "== the ${1}-s box ran out (exit $rc): ${*:2:2} ..." >&2
  fi
  return $rc
}

# eirm, 3 seeds (SEEDS), 100k env steps (TOTAL), under concurrent_runs: $1 its deadline flags,
# $2 the training flags
train_eirm() {
  python experiments/concurrent_runs.py --out /tmp/w/runs --pack "$OUT/runs.tar.gz" --video "$OUT" \
    $1 --common "$2 --seeds ${SEEDS:-0,1,2} --no-checkpoint-buffers --checkpoint-every 100000
                 --total-steps ${TOTAL:-100000}" --job "eirm::--algo eirm" > "$OUT/log.txt" 2>&1
}

# frames/s of one camera method ($1) alone at 4,096 envs, 128 x 160, in a process of its own
# timed out at $2 s (default 60); the rows of every method timed so far merged into
# $OUT/bench_render.json after each
render_row() {
  mkdir -p /tmp/fr
  echo "== bench_render 4096 $1"; boxed ${2:-60} python experiments/bench_render.py --scenes office \
    --num-envs 4096 --sizes 128x160 --mjx-ray-max-envs 0 --only $1 --json "/tmp/fr/$1.json"
  merge_rows /tmp/fr "$OUT/bench_render.json"
}

# env steps/s at 4,096 envs, 128 x 160, with the fused camera (its pixel noise in the kernel),
# the same camera with the noise after it in XLA (before session 16), and the reference camera,
# into $OUT/bench_env_4096.json, timed out at $1 s; the fusion autotuner off (the rangefinder)
env_rows() {
  echo "== bench_env 4096, fused (the fusion autotuner off for the rangefinder)"
  XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false boxed "$1" python \
    experiments/bench_env.py --scene office --num-envs 4096 --steps 20 \
    --cameras fused,fused_xla_noise,reference --json "$OUT/bench_env_4096.json"
}

# the learner's rows at the paper's networks and 128 x 160, bfloat16 (the GPU preset's encoder),
# 64 envs and 64 updates per iteration: $1 its time box (s), $2 the script, $3 batch sizes,
# $4 seeds (vmapped), $5 the JSON (a name under $OUT, or a path), $6.. more flags
train_rows() {
  local box=$1 script=$2 batch=$3 seeds=$4 json=$5; shift 5
  [[ $json = /* ]] || json=$OUT/$json  # a name under $OUT, or a path
  boxed "$box" python "$script" --algos eirm --num-envs 64 --iterations 2 --chunks 2 \
    --batch-size "$batch" --seeds "$seeds" --encoder-dtype bfloat16 --json "$json" "$@"
}

# the rows of every JSON file in folder $1, merged into the one file $2 (only 8 files come back)
merge_rows() {
  python -c "import json,glob; json.dump([r for f in sorted(glob.glob('$1/*.json')) for r in json.load(open(f))], open('$2','w'), indent=1)"
}

# the deployed step at batch 1, without and with XLA's command buffers (CUDA graphs) for every
# op; $1 each run's time box (s)
act_benches() {
  echo "== bench_act"; boxed "$1" python experiments/bench_act.py --algos eirm \
    --encoder-dtype float32 --json "$OUT/bench_act.json"
  echo "== bench_act, XLA command buffers (CUDA graphs) for every op"
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL --xla_gpu_graph_min_graph_size=1" \
    boxed "$1" python experiments/bench_act.py --algos eirm --encoder-dtype float32 \
    --json "$OUT/bench_act_graphs.json"
}

# issue 12's rows that an H100 has not yet measured, about 4 minutes: the fused and the
# reference camera at 4,096 envs (both rows merged into bench_render.json), the env step's three
# paths, the deployed step profiled
short_rows() {
  export XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false
  render_row camera_fused 60
  render_row camera 40
  unset XLA_FLAGS
  env_rows 80
  echo "== bench_act"; boxed 45 python experiments/bench_act.py --algos eirm \
    --encoder-dtype float32 --profile /tmp/actprof --json "$OUT/bench_act.json"
}

# the office reproduction at REPRO_STEPS env steps per seed (default 24k), 3 seeds, in two calls
# (the device's 30 minutes per session allow about two ~9-minute calls): $1 the methods, $2 the
# --jobs. Part 2 continues the directory part 1 brought back (carried as .repro/repro): finished
# runs are reused, so its report covers all six methods. Packed every 45 s, checkpoints left out.
reproduce() {
  mkdir -p /tmp/w
  if [ -d .repro/repro ]; then cp -r .repro/repro /tmp/w/repro; fi
  ( while sleep 45; do tar --exclude=checkpoints -czf "$OUT/repro.tgz.part" -C /tmp/w repro \
      2>/dev/null && mv "$OUT/repro.tgz.part" "$OUT/repro.tar.gz"; done ) &
  local packer=$!
  date -u; boxed "${REPRO_TIMEOUT_S:-520}" python -m experiments.reproduce \
    --scene office --seeds 0,1,2 --algos "$1" --jobs "$2" --total-steps "${REPRO_STEPS:-24000}" \
    --buffer-size "${REPRO_STEPS:-24000}" --time-limit-s "${REPRO_TRAIN_S:-380}" \
    --no-checkpoint-buffers --out /tmp/w/repro
  echo "reproduce exited with $? at $(date -u)"
  kill $packer 2>/dev/null
  tar --exclude=checkpoints -czf "$OUT/repro.tar.gz" -C /tmp/w repro
}

# the learner's rows at the paper's networks and 128 x 160 (bfloat16 encoder, 64 envs, 64 updates
# per iteration) with the seeds' convolutions as given (TrainConfig.seed_conv), merged into
# $OUT/bench_train_seeds.json as each process ends: $1 time box (s), $2 name, $3 batch sizes,
# $4 seeds, $5 seed convs, $6.. more flags
rows() {
  local box=$1 name=$2 batch=$3 seeds=$4 conv=$5; shift 5
  export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
  mkdir -p /tmp/bt
  echo "== bench_train $name: batch $batch, seeds $seeds, seed conv $conv"
  train_rows "$box" experiments/bench_train.py "$batch" "$seeds" "/tmp/bt/$name.json" \
    --seed-conv "$conv" "$@"
  merge_rows /tmp/bt "$OUT/bench_train_seeds.json"
}

case "${1:-}" in
repro)
  # the whole office reproduction in one call: the six methods at once (REPRO_JOBS, default 6),
  # REPRO_STEPS env steps per seed (default 16k, as much as ~5 minutes of a shared card holds),
  # then a GIF of its eirm agent. Programs compiled by the workers are reused by the report's
  # computing-time and Fig. 8 stages through JAX's persistent compilation cache.
  # Session 7 on one H100: the workers took 427 s with a 300-s training box (the learners
  # stopped at 9.6-12.8k steps), the report 57 s more; a budget that learns needs one or two
  # methods a call (REPRO_ALGOS, REPRO_JOBS, REPRO_STEPS=100000, .repro/repro carried back).
  export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
  REPRO_STEPS=${REPRO_STEPS:-16000} REPRO_TRAIN_S=${REPRO_TRAIN_S:-280} \
    REPRO_TIMEOUT_S=${REPRO_TIMEOUT_S:-500} reproduce "${REPRO_ALGOS:-sac,sac_lag,mbpo,smbpo,mpc_cbf,eirm}" \
    "${REPRO_JOBS:-6}" > "$OUT/log.txt" 2>&1
  # (session 7: 60 s did not finish two episodes at stride 2; one at stride 4 draws a quarter)
  boxed 75 python -m eirm_jax.evaluate --run /tmp/w/repro/runs/office_eirm --scenes office \
    --noise level0 --episodes 8 --video "$OUT/eirm_office.gif" --video-episodes 1 \
    --video-stride 4 >> "$OUT/log.txt" 2>&1
  ;;
repro_a)
  reproduce sac,sac_lag,mbpo,mpc_cbf 4 > "$OUT/log.txt" 2>&1
  ;;
repro_b)
  # eirm and smbpo, then the report over all six, and a GIF of the reproduction's eirm agent
  reproduce sac,sac_lag,mbpo,smbpo,mpc_cbf,eirm 2 > "$OUT/log.txt" 2>&1
  boxed 90 python -m eirm_jax.evaluate --run /tmp/w/repro/runs/office_eirm --scenes office \
    --noise level0 --episodes 8 --video "$OUT/eirm_office.gif" --video-episodes 2 \
    --video-stride 2 >> "$OUT/log.txt" 2>&1
  ;;
canteen)
  # TRAIN_S (default 400) trades the training budget against the call's exposure to a machine
  # taken back mid-call: 400 s of training is about 9 minutes of call
  T=${TRAIN_S:-400}
  train_eirm "--deadline-s $((T + 120)) --video-deadline-s $((T + 185)) --maze-episodes 0" \
    "--scene canteen --eval-episodes 100 --time-limit-s $T"
  ;;
multiscene)
  # the zero-shot test in both mazes (maze_forward: session 6's variant, nearer the paper's)
  # TRAIN_S (default 300) of training, then the office/canteen test, the mazes and a GIF, all
  # inside one call's 600 s. The GIF films VIDEO_SCENE (default maze_forward: session 14's
  # agent hit a maze wall within 30-45 steps, and the film shows how; its office GIF is in docs/).
  # TRAIN_SCENES (default office,canteen) picks the training scenes, e.g.
  # office_partitioned,canteen: the office with a wall across its central aisle (session 15)
  # TRAIN_FLAGS adds training flags, e.g. "--range-inputs 16" (the agent reads the rangefinder
  # ring beside the camera, session 22)
  # The maze stage gets 90 s after the training's deadline (session 16: the final test of two
  # scenes ran 88 s past T, and the maze test then ran out of 55 s while compiling); the whole
  # call is about T + 250 s, so TRAIN_S=300 inside a `timeout 560`
  T=${TRAIN_S:-300}
  train_eirm "--deadline-s $((T + 110)) --maze-deadline-s $((T + 200)) --video-deadline-s $((T + 250))
              --maze-episodes 20 --maze-scenes maze,maze_forward
              --video-scene ${VIDEO_SCENE:-maze_forward}" \
    "--scene ${TRAIN_SCENES:-office,canteen} --eval-episodes 50 --time-limit-s $T ${TRAIN_FLAGS:-}"
  ;;
multiscene_ckpts)
  # issue 11 item 6, about 9 minutes: session 27's maze recipe (office_walls + canteen, the
  # rangefinder ring) at the paper's scale with SEEDS (default 0,1) vmapped for TRAIN_S
  # (default 270) s, a checkpoint kept every CKPT_EVERY chunks (default 10: 32,000 steps a
  # seed), then maze_forward and maze tested zero-shot at level 0 at every checkpoint
  # (MAZE_EPISODES, default 20, a seed), since one agent's maze score swings between its
  # checkpoints (session 29); the run packed into runs.tar.gz, its checkpoints left out
  T=${TRAIN_S:-270}
  seeds=${SEEDS:-0,1}
  python experiments/concurrent_runs.py --out /tmp/w/runs --pack "$OUT/runs.tar.gz" \
    --deadline-s $((T + 110)) --maze-deadline-s $((T + 240)) \
    --maze-episodes ${MAZE_EPISODES:-20} --maze-scenes maze_forward,maze \
    --maze-flags "--every-checkpoint --noise level0" \
    --common "--scene office_walls,canteen --range-inputs 16 --eval-episodes 20
              --eval-noise level0 --time-limit-s $T --seeds $seeds --no-checkpoint-buffers
              --checkpoint-every ${CKPT_EVERY:-10} --keep-checkpoints 0
              --total-steps ${TOTAL:-200000}" \
    --job "eirm::--algo eirm" > "$OUT/log.txt" 2>&1
  for s in ${seeds//,/ }; do
    echo "== collisions.py, maze_forward, seed $s" >> "$OUT/log.txt"
    boxed 75 python experiments/collisions.py --run /tmp/w/runs/eirm --scene maze_forward \
      --episodes 20 --run-seed $s > /tmp/w/runs/eirm/collisions_maze_forward_seed$s.jsonl \
      2>> "$OUT/log.txt"
    python -c "import sys; sys.path[:0] = ['experiments', '.']; import concurrent_runs, pathlib
concurrent_runs.pack(pathlib.Path('/tmp/w/runs'), pathlib.Path('$OUT/runs.tar.gz'))"
  done
  ;;
corridors)
  # issue 11's maze question at the paper's scale: eirm trained on the corridor hall of
  # experiments/corridors.py (gaps moving every episode) and the canteen, TRAIN_S (default 300)
  # of training, then both mazes and the office zero-shot (20 episodes x 3 levels); the run
  # packed into runs.tar.gz (checkpoints left out) after each stage
  T=${TRAIN_S:-300}
  {
    boxed $((T + 120)) python experiments/corridors.py train -- --scene corridors,canteen \
      --algo eirm --seeds 0 --total-steps ${TOTAL:-200000} --time-limit-s $T --eval-episodes 50 \
      --no-checkpoint-buffers --checkpoint-every 100000 --out /tmp/w/runs/eirm
    echo "train exited with $? at $(date -u)"
    tar --exclude=checkpoints -czf "$OUT/runs.tar.gz" -C /tmp/w runs
    boxed 150 python experiments/corridors.py evaluate -- --run /tmp/w/runs/eirm \
      --scenes maze_forward,maze,office --episodes 20 --out /tmp/w/runs/eirm/zero_shot.jsonl
    echo "evaluate exited with $? at $(date -u)"
    # where it collides in maze_forward (session 19: every CPU agent at one wall end)
    boxed 90 python -c "import sys; sys.path[:0] = ['experiments', '.']; import corridors
corridors.register(); import collisions
collisions.main(['--run', '/tmp/w/runs/eirm', '--scene', 'maze_forward', '--episodes', '20'])" \
      > /tmp/w/runs/eirm/collisions_maze_forward.jsonl
    tar --exclude=checkpoints -czf "$OUT/runs.tar.gz" -C /tmp/w runs
  } > "$OUT/log.txt" 2>&1
  ;;
mbpo)
  # mbpo at MBPO's mix (half of each batch synthetic) and at the mix the CPU preset measured
  # best (session 6: --real-ratio 0.9 learns, 0.5 does not), 3 seeds each, sharing the card
  # (each process at 45 % of its memory)
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 python experiments/concurrent_runs.py --out /tmp/w/runs \
    --pack "$OUT/runs.tar.gz" --deadline-s 500 --maze-episodes 0 \
    --common "--scene office --seeds 0,1,2 --eval-episodes 100 --no-checkpoint-buffers
              --checkpoint-every 100000 --total-steps 100000 --time-limit-s ${TRAIN_S:-360}" \
    --job "mbpo_rr05::--algo mbpo --real-ratio 0.5" --job "mbpo_rr${RR:-09}::--algo mbpo --real-ratio 0.${RR:-9}" \
    > "$OUT/log.txt" 2>&1
  ;;
camera)
  # each method in its own process under a time limit, with its profile (top kernels named back
  # to source lines): the cameras at 1,024 and 4,096 envs, every frame written out as the env
  # does; the brute-force caster's distances alone stall in XLA's GPU autotuner (session 6), so
  # its row is taken with autotuning off
  {
    echo "== bench_render 1024, 4096"; boxed 330 python experiments/bench_render.py \
      --scenes office --num-envs 1024,4096 --sizes 128x160 --isolate-s 45 --mjx-ray-max-envs 1024 \
      --profile /tmp/prof --json "$OUT/bench_render.json"
    # the fusion autotuner alone (native against Triton emitters; tue-bmd/zea#599 reports the
    # same catastrophic compile for large reductions), then all autotuning
    echo "== the reference caster, --xla_gpu_experimental_enable_fusion_autotuner=false"
    XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false boxed 60 python \
      experiments/bench_render.py --scenes office --num-envs 4096 --sizes 128x160 \
      --mjx-ray-max-envs 0 --only caster --json "$OUT/bench_render_caster.json"
    echo "== the reference caster, --xla_gpu_autotune_level=0"
    XLA_FLAGS=--xla_gpu_autotune_level=0 boxed 60 python experiments/bench_render.py \
      --scenes office --num-envs 4096 --sizes 128x160 --mjx-ray-max-envs 0 --only caster \
      --json "$OUT/bench_render_caster_noautotune.json"
  } > "$OUT/log.txt" 2>&1
  ;;
camera_env)
  # a short call after `repro` on the same warm machine: the cameras at 4,096 envs, every frame
  # written out, profiled; then the env step at 4,096 envs
  {
    echo "== bench_render 4096"; boxed 200 python experiments/bench_render.py \
      --scenes office --num-envs 4096 --sizes 128x160 --isolate-s 38 --mjx-ray-max-envs 0 \
      --profile /tmp/prof --json "$OUT/bench_render.json"
    echo "== bench_env 4096, the fusion autotuner off (its rangefinder casts distances alone)"
    XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false boxed 120 python \
      experiments/bench_env.py --scene office --num-envs 4096 --steps 20 \
      --json "$OUT/bench_env_4096.json"
  } > "$OUT/log.txt" 2>&1
  ;;
bench)
  # each stage has its own time box, so one slow stage cannot take the others' results with it
  {
    echo "== bench_env"; boxed 120 python experiments/bench_env.py --scene office --num-envs 1024 \
      --steps 20 --cameras auto,reference --json "$OUT/bench_env.json"
    echo "== bench_env 4096, the fusion autotuner off (its rangefinder casts distances alone)"
    XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false boxed 120 python \
      experiments/bench_env.py --scene office --num-envs 4096 --steps 20 \
      --json "$OUT/bench_env_4096.json"
    echo "== bench_train (with one profiled chunk per configuration)"
    # bfloat16, the GPU preset's encoder (sessions 5-6 timed float32 at batch 256, one seed:
    # 35.8-36.6k gradient samples/s), after the random-offset fix
    boxed 400 python experiments/bench_train.py --algos eirm --num-envs 256 --iterations 4 \
      --chunks 2 --batch-size 256,1024 --seeds 1,3 --encoder-dtype bfloat16 --profile /tmp/prof \
      --json "$OUT/bench_train.json"
  } > "$OUT/log.txt" 2>&1
  ;;
fused)
  # the fused camera (envs.fused_camera), most important first: its exactness test with the
  # kernel compiled by Triton (pytest's wheel carried); frames/s of it and of the reference
  # camera, one process per method (their rows merged into one JSON after each); the env step
  # at 4,096 envs with it; other blocks and no culling; the deployed step
  {
    render_row camera_fused 100  # first: it shows at once whether Triton compiles the kernel
    echo "== tests/test_fused_camera.py on the GPU (compiled)"
    # (JAX_PLATFORMS=cuda: tests/conftest.py otherwise pins the CPU, as session 9 found)
    JAX_PLATFORMS=cuda boxed 150 python -m pytest -o addopts="" -q -x tests/test_fused_camera.py \
      -k "not lowers"
    render_row camera
    env_rows 120
    echo "== bench_act"; boxed 75 python experiments/bench_act.py --algos eirm \
      --encoder-dtype float32,bfloat16 --profile /tmp/actprof --json "$OUT/bench_act.json"
    for m in camera_fused_b128 camera_fused_b512 camera_fused_brute; do render_row $m; done
  } > "$OUT/log.txt" 2>&1
  ;;
fused_rows)
  # the fused camera's and the env step's rows only (`fused`'s first, third and fourth stages),
  # for a call of under 5 minutes: frames/s of the fused and the reference camera, one process
  # each (merged into bench_render.json), then env steps/s at 4,096 envs with each
  # (fused_xla_noise: the pixel noise after the kernel, in XLA, as before session 16 moved it
  # into the kernel), then the in-kernel noise's tests compiled by Triton
  {
    render_row camera_fused 90
    render_row camera 60
    env_rows 150
    echo "== bench_noise"; boxed 40 python experiments/bench_noise.py --num-envs 1024,4096 \
      --sizes 128x160 --json "$OUT/bench_noise.json"
    echo "== the fused camera's uint8 frames and env observations on the GPU (compiled)"
    JAX_PLATFORMS=cuda boxed 100 python -m pytest -o addopts="" -q -x \
      tests/test_fused_camera.py -k "block_sizes or env_observations"
  } > "$OUT/log.txt" 2>&1
  ;;
scaling)
  # issue 12 item 5: where each stage saturates, with the fused camera the env uses on a GPU:
  # frames/s of the camera alone and env steps/s (with the camera, and physics alone) against
  # the number of envs; the fusion autotuner off (as for `fused`). ENVS, SIZES, RENDER_S and
  # ENV_S shorten it (e.g. ENVS=1024,4096,8192 SIZES=128x160 for a call of about 4 minutes)
  {
    export XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false
    echo "== bench_render ${ENVS:-1024,4096,8192}, fused"; boxed ${RENDER_S:-200} python \
      experiments/bench_render.py --scenes office --num-envs "${ENVS:-1024,4096,8192}" \
      --sizes "${SIZES:-128x160,64x80}" --mjx-ray-max-envs 0 --only camera_fused \
      --json "$OUT/bench_render_scaling.json"
    echo "== bench_env ${ENVS:-256,1024,4096,8192}, fused"; boxed ${ENV_S:-240} python \
      experiments/bench_env.py --scene office --num-envs "${ENVS:-256,1024,4096,8192}" \
      --steps 20 --cameras fused --json "$OUT/bench_env_scaling.json"
  } > "$OUT/log.txt" 2>&1
  ;;
learner_sweep)
  # issue 12's pending H100 rows in one call of about 9 minutes, most wanted first: the fused
  # camera at 4,096 and 8,192 envs and the reference caster at 4,096 (the ratio's baseline), the
  # env step at 4,096 envs with each camera path (the fusion autotuner off for these, as for
  # `fused`); then the learner over batch 32 and 1,024 with 1 and 3 seeds vmapped (each row
  # saved as it is timed), one profiled chunk at batch 256 (its top kernels named back to
  # source lines in log.txt), and the deployed step, profiled. `camera_sweep` has the rest.
  {
    echo "== bench_render 4096,8192, fused"
    XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false boxed 70 python \
      experiments/bench_render.py --scenes office --num-envs 4096,8192 --sizes 128x160 \
      --mjx-ray-max-envs 0 --only camera_fused --json "$OUT/bench_render_fused.json"
    XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false render_row camera 45
    env_rows 85
    echo "== bench_train, batch 32,1024 x seeds 1,3"
    train_rows 200 experiments/bench_train.py 32,1024 1,3 bench_train_sweep.json
    echo "== bench_train, batch 256, one seed, profiled"
    train_rows 90 experiments/bench_train.py 256 1 bench_train_profile.json --profile /tmp/prof
    echo "== bench_act"; boxed 50 python experiments/bench_act.py --algos eirm \
      --encoder-dtype float32 --profile /tmp/actprof --json "$OUT/bench_act.json"
  } > "$OUT/log.txt" 2>&1
  ;;
seeds_sweep)
  # issue 12 item 3, about 9 minutes: the learner at the paper's networks and 128 x 160
  # (bfloat16 encoder, 64 envs, 64 updates per iteration) with the seeds' convolutions both
  # ways (TrainConfig.seed_conv: unrolled, one plain convolution per seed, against patches,
  # batched over the seeds as batched matmuls): batch 32 with 1 and 3 seeds, batch 256 with 1
  # and 3, batch 1,024 with 1, a profiled chunk of 3 seeds at batch 32, one seed at batch 32
  # with patches (--conv-impl), then batch 1,024 with 3 seeds if time is left; every row
  # merged into $OUT/bench_train_seeds.json as its process ends
  {
    rows 190 a_b32 32 1,3 unrolled,patches
    rows 120 b_b256 256 1,3 patches
    rows 70 c_b1024 1024 1 unrolled
    rows 75 d_b32_profile 32 3 patches --profile /tmp/prof
    rows 55 e_b32_one_seed_patches 32 1 unrolled --conv-impl patches
    rows 90 f_b1024_s3 1024 3 patches
  } > "$OUT/log.txt" 2>&1
  ;;
short12)
  # `learner_sweep` cut to about 6 minutes for a nearly spent device budget: `h100_rows`, then
  # the learner at batch 32 with 1 and 3 seeds
  {
    short_rows
    echo "== bench_train, batch 32 x seeds 1,3"
    train_rows 110 experiments/bench_train.py 32 1,3 bench_train_b32.json
  } > "$OUT/log.txt" 2>&1
  ;;
h100_rows)
  # `short12` without the learner, about 4 minutes, for a budget of about 5 minutes
  short_rows > "$OUT/log.txt" 2>&1
  ;;
h100_min)
  # the least of it, about 3 minutes. On an H100, the first time on this machine: the fused
  # camera at 4,096 envs and the env step's paths (no H100 has those rows yet). On another card
  # (an H200 has them, sessions 16-19), or a second time on the same warm machine: the learner
  # at batch 32 with 1 seed and 3 seeds both ways (`seeds_sweep`'s first rows)
  {
    if nvidia-smi --query-gpu=name --format=csv,noheader | grep -q H100 \
        && [ ! -e /tmp/.h100_min_done ]; then
      touch /tmp/.h100_min_done
      export XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false
      render_row camera_fused 60
      unset XLA_FLAGS
      env_rows 80
    else
      rows 170 a_b32 32 1,3 unrolled,patches
    fi
  } > "$OUT/log.txt" 2>&1
  ;;
camera_sweep)
  # issue 12 items 1, 2 and 5 in one call of about 8 minutes: the fused camera against envs and
  # sizes, the reference caster at 4,096 envs (the ratio's baseline), the env step against envs
  # with the fused camera, the three env paths at 4,096 envs, the in-kernel noise's tests
  # compiled by Triton; the fusion autotuner off (as for `fused`)
  {
    export XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false
    echo "== bench_render 1024,4096,8192 x 128x160,64x80, fused"; boxed 130 python \
      experiments/bench_render.py --scenes office --num-envs 1024,4096,8192 \
      --sizes 128x160,64x80 --mjx-ray-max-envs 0 --only camera_fused \
      --json "$OUT/bench_render_scaling.json"
    render_row camera 50
    echo "== bench_render 1024, vmap(mjx.ray) over the same rays and geoms"; boxed 50 python \
      experiments/bench_render.py --scenes office --num-envs 1024 --sizes 128x160 \
      --mjx-ray-max-envs 1024 --only mjx.ray --json "$OUT/bench_render_mjx_ray.json"
    echo "== bench_env 256,1024,4096,8192, fused"; boxed 180 python \
      experiments/bench_env.py --scene office --num-envs 256,1024,4096,8192 \
      --steps 20 --cameras fused --json "$OUT/bench_env_scaling.json"
    env_rows 90
    echo "== the fused camera's uint8 frames and env observations on the GPU (compiled)"
    JAX_PLATFORMS=cuda boxed 80 python -m pytest -o addopts="" -q -x \
      tests/test_fused_camera.py -k "block_sizes or env_observations"
  } > "$OUT/log.txt" 2>&1
  ;;
scenes_sweep)
  # issue 12 item 1 on every registered scene, about 5 minutes: per scene, one process
  # (SCENE_S-s box, default 50) timing the fused camera, the reference camera and
  # vmap(mjx.ray) (mjx.ray at 1,024 envs only) at SCENE_ENVS envs (default 1,024 and 4,096) and
  # SCENE_SIZES (default 128 x 160), side by side with the ratios (the office's full grid of
  # envs and sizes is `camera_sweep`; SCENE_ENVS=1024,4096,8192 SCENE_SIZES=128x160,64x80
  # SCENE_S=90 gives it on every scene in about 9 minutes: 80 s cut the canteen's and
  # office_walls' 8,192-env 64 x 80 rows, session 31); the rows of every scene merged into
  # $OUT/bench_render_scenes.json after each; the fusion autotuner off (as for `fused`)
  {
    export XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false
    mkdir -p /tmp/sc
    for scene in office canteen maze maze_forward office_walls office_partitioned; do
      echo "== bench_render $scene"; boxed ${SCENE_S:-50} python experiments/bench_render.py \
        --scenes $scene --num-envs ${SCENE_ENVS:-1024,4096} --sizes ${SCENE_SIZES:-128x160} \
        --mjx-ray-max-envs 1024 --methods camera,camera_fused,mjx.ray --json "/tmp/sc/$scene.json"
      merge_rows /tmp/sc "$OUT/bench_render_scenes.json"
    done
  } > "$OUT/log.txt" 2>&1
  ;;
close12)
  # issue 12's last rows, about 7 minutes: the learner at its best rate (batch 1,024, one seed,
  # bfloat16) and at Table III's batch 32 with 1 and 3 seeds, each with one chunk profiled (its
  # top device ops in the row and the log: what explains the 250k and 1.5x misses with today's
  # code; the newest learner profile was session 5's, float32, before the fused critics); the
  # fused env step at 8,192 envs and the canteen's and office_walls' 64 x 80 camera at 8,192
  # envs (session 31's boxes ran out before them)
  {
    export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
    mkdir -p /tmp/bt
    echo "== bench_train, batch 1024, 1 seed, profiled"; train_rows 150 experiments/bench_train.py \
      1024 1 /tmp/bt/b1024_s1.json --profile /tmp/prof_b1024
    merge_rows /tmp/bt "$OUT/bench_train_profiled.json"
    for seeds in 1 3; do
      echo "== bench_train, batch 32, $seeds seed(s), profiled"; train_rows 100 \
        experiments/bench_train.py 32 $seeds /tmp/bt/b32_s$seeds.json --profile /tmp/prof_b32_$seeds
      merge_rows /tmp/bt "$OUT/bench_train_profiled.json"
    done
    echo "== bench_env 8192, fused"; XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false \
      boxed 70 python experiments/bench_env.py --scene office --num-envs 8192 --steps 20 \
      --cameras fused --json "$OUT/bench_env_8192.json"
    mkdir -p /tmp/sc
    for scene in canteen office_walls; do
      echo "== bench_render $scene 8192 64x80"; XLA_FLAGS=--xla_gpu_experimental_enable_fusion_autotuner=false \
        boxed 45 python experiments/bench_render.py --scenes $scene --num-envs 8192 --sizes 64x80 \
        --mjx-ray-max-envs 0 --methods camera,camera_fused --json "/tmp/sc/$scene.json"
      merge_rows /tmp/sc "$OUT/bench_render_8192_64x80.json"
    done
  } > "$OUT/log.txt" 2>&1
  ;;
augment)
  # issue 12 item 3, about 6 minutes: the learner's image input alone (experiments/
  # bench_augment.py: session 32's profile had it at the top of an update), then the learner at
  # batch 1,024 with today's code and with the code of BASE (default 1bb70af, before the frame
  # indices were materialised and the first conv's channels padded), then today's at batch 32
  # with 3 and 1 seeds; each row's JSON written as it ends (a call cut short keeps the rows)
  {
    export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
    echo "== bench_augment"; boxed 120 python experiments/bench_augment.py --batch 32,1024 \
      --repeats 5 --json "$OUT/bench_augment.json"
    mkdir -p /tmp/bt /tmp/old
    echo "== bench_train, batch 1024, 1 seed"; train_rows 110 experiments/bench_train.py \
      1024 1 /tmp/bt/b1024_s1.json
    merge_rows /tmp/bt "$OUT/bench_train_augment.json"
    git archive "${BASE:-1bb70af}" eirm_jax envs xml experiments | tar -x -C /tmp/old
    echo "== bench_train, batch 1024, 1 seed, at ${BASE:-1bb70af}"
    ( cd /tmp/old && export PYTHONPATH=/tmp/site:/tmp/old && train_rows 110 \
      experiments/bench_train.py 1024 1 "$OUT/bench_train_base.json" )
    for seeds in 3 1; do
      echo "== bench_train, batch 32, $seeds seed(s)"; train_rows 90 experiments/bench_train.py \
        32 $seeds /tmp/bt/b32_s$seeds.json
      merge_rows /tmp/bt "$OUT/bench_train_augment.json"
    done
  } > "$OUT/log.txt" 2>&1
  ;;
learner)
  # issue 12 item 3: gradient samples/s at the paper's networks and 128 x 160, bfloat16 (the GPU
  # preset's encoder), batch 256 with 1 and 3 seeds vmapped (profiled), batch 1,024 with one;
  # between them batch 256 of the code before the fused critic ensemble, when carried as .old/
  # (`git archive 5679e81 eirm_jax envs xml experiments/bench_train.py experiments/profiling.py
  # | tar -x -C .old`, then give .old/experiments/bench_train.py today's `_flops` and
  # `update_flops`: its FLOP count crashed on jax 0.11's CUDA backend, session 14); then the
  # deployed step
  {
    echo "== bench_train, batch 256"; train_rows 100 experiments/bench_train.py 256 1 \
      bench_train.json --profile /tmp/prof
    if [ -d .old ]; then
      echo "== bench_train, batch 256, before the fused critics"
      train_rows 80 .old/experiments/bench_train.py 256 1 bench_train_old.json
    fi
    echo "== bench_train, batch 256, 3 seeds"; train_rows 90 experiments/bench_train.py 256 3 \
      bench_train_s3.json
    echo "== bench_train, batch 256, flat optimiser"; train_rows 80 experiments/bench_train.py \
      256 1 bench_train_flat.json --flat-optimizer
    echo "== bench_act"; boxed 45 python experiments/bench_act.py --algos eirm \
      --encoder-dtype float32 --json "$OUT/bench_act.json"
    echo "== bench_train, batch 1024"; train_rows 90 experiments/bench_train.py 1024 1 \
      bench_train_b1024.json
  } > "$OUT/log.txt" 2>&1
  ;;
quick)
  # the camera and the deployed step only, for a call of about 3 minutes
  {
    echo "== bench_render"; boxed 130 python experiments/bench_render.py --scenes office \
      --num-envs 1024 --sizes 128x160 --mjx-ray-max-envs 0 --isolate-s 30 \
      --json "$OUT/bench_render.json"
    act_benches 45
  } > "$OUT/log.txt" 2>&1
  ;;
*)
  echo "usage: $0 close12|augment|learner_sweep|seeds_sweep|short12|h100_rows|h100_min|camera_sweep|scenes_sweep|repro|repro_a|repro_b|camera_env|canteen|multiscene|mbpo|camera|bench|learner|scaling|quick|fused|fused_rows" >&2; exit 2
  ;;
esac
tail -30 "$OUT/log.txt"
