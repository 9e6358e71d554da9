#!/usr/bin/env bash
# One device call: env/physics/LiDAR benchmarks, caster comparison, train step.
# Usage on the device: source .device/prelude.sh && bash bench/gpu_round.sh
set -u
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
python3 -m bench.run --out "$OUT/bench" --envs "${ENVS:-4096}" --only floor,env,lidar \
  --lidar-rays "${RAYS:-1000,4000}" --steps 10 --repeats 3 2>&1 | grep -v -i warp | tee "$OUT/bench.log"
python3 -m bench.lidar_bench --envs "${LB_ENVS:-1024,4096}" --rays "${LB_RAYS:-4000,20000}" \
  --casters ours_static,ours_sensor_static,mjx,mujoco_lidar --repeats 5 \
  --max-case-seconds 10 --out "$OUT/lidar_bench.json" 2>&1 | grep -v -i warp | tee "$OUT/lidar_bench.log"
if [ "${TRAIN:-1}" = 1 ]; then
  python3 -m bench.run --out "$OUT/train" --envs "${ENVS:-4096}" --only train --lidar-rays 4000 \
    --repeats 2 2>&1 | grep -v -i warp | tee "$OUT/train.log"
fi
