#!/usr/bin/env bash
# On the workstation, after a device call of bench/gpu_train.sh: keep what it sent back.
# Usage: bash bench/collect_chunk.sh <files_at of the reply> <run name> [card label, e.g. h100]
#   .carry/<run>.tgz.* + .carry/jaxcache.tgz   the exact resumable state (git-ignored)
#   runs/<run>/                                 the run folder, unpacked
#   training/<run>/policy/                      its latest export (committed)
#   training/<run>/log.jsonl                    the new chunk lines appended (committed)
#   bench/results/<date>_<card>_train_<run>_chunk<N>.log   the raw log (committed)
set -euo pipefail
F=$1; R=$2; CARD=${3:-gpu}
[ -f "$F/chunks_$R.jsonl" ] || { echo "no $F/chunks_$R.jsonl: the call trained no step" >&2; exit 1; }
mkdir -p .carry training/"$R"/policy
rm -f .carry/"$R".tgz.* && cp "$F/$R".tgz.* .carry/ && chmod u+w .carry/"$R".tgz.*
if [ -f "$F/jaxcache.tgz" ]; then rm -f .carry/jaxcache.tgz; cp "$F/jaxcache.tgz" .carry/; chmod u+w .carry/jaxcache.tgz; fi
rm -rf runs/"$R" && mkdir -p runs/"$R" && cat .carry/"$R".tgz.* | tar xz -C runs/"$R"
[ -f "$F/policy_$R.tgz" ] && tar xzf "$F/policy_$R.tgz" -C runs/"$R"   # sent apart
cp runs/"$R"/policy/policy.* training/"$R"/policy/ && chmod u+w training/"$R"/policy/policy.*
touch training/"$R"/log.jsonl
python3 - "$F/chunks_$R.jsonl" "training/$R/log.jsonl" <<'PY'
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
