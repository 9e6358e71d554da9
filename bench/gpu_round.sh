#!/usr/bin/env bash
# One device call: physics floor, env step with/without LiDAR, policy forward, train
# step, Brax PPO (bench.run), then the caster comparison (bench.lidar_bench).
# Usage on the device: source .device/prelude.sh && bash bench/gpu_round.sh
# Knobs (env vars): ENVS, RAYS, TRAIN_RAYS, TRAIN_VARIANTS, ONLY, LB_ENVS, LB_RAYS, LB_CASTERS,
# RUN_SECS / LB_SECS (time caps of the two parts), LIDAR_BENCH=0 (skip the casters),
# SHC_COMMIT (the commit sent: the device copy's .git can be stale), SPLIT_VARIANTS
# (rows of --only split), FLOOR_VARIANTS (env settings of extra floor rows), JAXCACHE=1 (start from .carry/jaxcache.tgz),
# PROFILE=<regex of row labels, e.g. '^update'; '.' = all> (bench.run --profile: one jax.profiler
# trace per matching row, back as $OUT/profile.tgz when it fits one returned file).
# PRELUDE_S (default 40: the seconds the prelude took before this script): the two parts'
# caps are clamped to what is left of the call's 600 s (a margin kept for packing the
# cache), so a killed call does not lose the rows' files.
set -u
T0=$(date +%s)
left() { echo $(( 560 - ${PRELUDE_S:-40} - ($(date +%s) - T0) )); }
clamp() {  # clamp <requested seconds> <label>: the cap, lowered to the time left
  local want=$1 have; have=$(left)
  if [ "$have" -lt "$want" ]; then echo "$2: cap lowered from $want s to $have s (time left)" >&2
    want=$have; fi
  echo "$want"
}
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT/bench"
export PYTHONUNBUFFERED=1
# Compile times are measurements here: the carried cache is used only with JAXCACHE=1;
# the cache this call fills is sent back ($OUT/jaxcache.tgz) for training calls.
source bench/jaxcache.sh
[ "${JAXCACHE:-0}" = 1 ] && jaxcache_restore
RUN_CAP=$(clamp "${RUN_SECS:-420}" bench.run)
timeout -k 20 "$RUN_CAP" python3 -m bench.run --out "$OUT/bench" --envs "${ENVS:-4096}" \
  --only "${ONLY:-floor,env,lidar,policy,train,brax}" --lidar-rays "${RAYS:-4000}" \
  --train-rays "${TRAIN_RAYS:-0}" --train-variants "${TRAIN_VARIANTS:-}" --split-variants "${SPLIT_VARIANTS:-}" --floor-variants "${FLOOR_VARIANTS:-}" ${PROFILE:+--profile /tmp/profile --profile-rows "$PROFILE"} --steps 10 --repeats 3 2>&1 | grep --line-buffered -v -i warp | tee "$OUT/bench.log"
if [ -n "${PROFILE:-}" ] && [ -d /tmp/profile ]; then  # one trace per row, sent back if small enough
  tar czf /tmp/profile.tgz -C /tmp profile
  size=$(stat -c %s /tmp/profile.tgz)
  if [ "$size" -le 15728640 ]; then cp /tmp/profile.tgz "$OUT/"; else
    echo "profile.tgz is $size bytes, over one returned file: not sent back"; du -sh /tmp/profile/*; fi
fi
[ "${LIDAR_BENCH:-1}" = 1 ] || { jaxcache_save; exit 0; }
LB_CAP=$(clamp "${LB_SECS:-150}" bench.lidar_bench)
[ "$LB_CAP" -ge 30 ] || { echo "bench.lidar_bench skipped: ${LB_CAP} s left"; jaxcache_save; exit 0; }
timeout -k 20 "$LB_CAP" python3 -m bench.lidar_bench --envs "${LB_ENVS:-4096}" \
  --rays "${LB_RAYS:-4000}" --casters "${LB_CASTERS:-ours_static,ours_sensor_static,mjx,mujoco_lidar}" \
  --repeats 5 --max-case-seconds 10 --out "$OUT/lidar_bench.json" 2>&1 | grep --line-buffered -v -i warp \
  | tee "$OUT/lidar_bench.log"
jaxcache_save
