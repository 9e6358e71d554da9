#!/usr/bin/env bash
# On the workstation, after a device call of bench/gpu_train.sh: keep what it sent back.
# Usage: bash bench/collect_chunk.sh <files_at of the reply> <run name> [card label, e.g. h100]
#   .carry/<run>.tgz.* + .carry/jaxcache.tgz   the exact resumable state (git-ignored)
#   runs/<run>/                                 the run folder, unpacked
#   training/<run>/policy/                      its latest export (committed)
#   training/<run>/log.jsonl                    the new chunk lines appended (committed)
#   bench/results/<date>_<card>_train_<run>_chunk<N>.log   the raw log (committed)
# A call killed at its time limit sends back only what gpu_train.sh's mirror had packed:
# the run as of its last checkpoint, no export, no chunks_<run>.jsonl. Then the chunk's
# line comes from the run's chunk_partial.json (shc.train.close_killed_chunk, as on the
# next launch) and training/<run>/policy stays.
set -euo pipefail
F=$1; R=$2; CARD=${3:-gpu}
ls "$F/$R".tgz.* >/dev/null 2>&1 || { echo "no $F/$R.tgz.*: the call sent back no checkpoint" >&2; exit 1; }
mkdir -p .carry training/"$R"/policy
rm -rf /tmp/collect_"$R" && mkdir -p /tmp/collect_"$R"
cat "$F/$R".tgz.* | tar xz -C /tmp/collect_"$R"  # check the parts before replacing anything
rm -f .carry/"$R".tgz.* && cp "$F/$R".tgz.* .carry/ && chmod u+w .carry/"$R".tgz.*
if [ -f "$F/jaxcache.tgz" ]; then rm -f .carry/jaxcache.tgz; cp "$F/jaxcache.tgz" .carry/; chmod u+w .carry/jaxcache.tgz; fi
rm -rf runs/"$R" && mkdir -p runs && mv /tmp/collect_"$R" runs/"$R"
if [ -f "$F/policy_$R.tgz" ]; then  # sent apart
  tar xzf "$F/policy_$R.tgz" -C runs/"$R"
  cp runs/"$R"/policy/policy.* training/"$R"/policy/ && chmod u+w training/"$R"/policy/policy.*
else
  echo "no $F/policy_$R.tgz (the call was killed before its export): training/$R/policy kept" >&2
fi
# a killed chunk's line (chunk_partial.json) goes into the run's chunks.jsonl exactly as the
# next launch of shc.train would put it there; the run's chunks.jsonl then holds every line
k=$(ls runs/"$R"/checkpoints | grep -E '^[0-9]+$' | sort -n | tail -1)
PYTHONPATH=. python3 -c 'import sys; from shc.train import close_killed_chunk as c; c(sys.argv[1], int(sys.argv[2]))' \
  runs/"$R" "$k"
src=runs/"$R"/chunks.jsonl
[ -f "$src" ] || { echo "no chunk line came back (chunks.jsonl, chunk_partial.json)" >&2; src=/dev/null; }
touch training/"$R"/log.jsonl
python3 - "$src" "training/$R/log.jsonl" <<'PY'
import json, sys
src, dst = sys.argv[1:]
key = lambda l: (json.loads(l)["date"], json.loads(l)["start_step"])
have = {key(l) for l in open(dst) if l.strip()}
new = [l for l in open(src) if l.strip() and key(l) not in have]
open(dst, "a").writelines(new)
print(f"{len(new)} new chunk line(s) in {dst}")
PY
n=$(grep -c . training/"$R"/log.jsonl)
if [ -f "$F/train_$R.log" ]; then
  out=bench/results/$(date -u +%F)_${CARD}_train_${R}_chunk${n}.log
  cp "$F/train_$R.log" "$out" && chmod u+w "$out" && echo "raw log: $out"
fi
tail -n 1 training/"$R"/log.jsonl
