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
# ... and that they hold a complete checkpoint of this run, not older than the one kept
# (a call that started fresh or restored a broken carry must not replace it; FORCE=1 does)
latest() { ls "$1" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1 || true; }
got=$(latest /tmp/collect_"$R"/checkpoints)
[ -n "$got" ] && [ -f /tmp/collect_"$R"/checkpoints/"$got"/shc_files.json ] \
  || { echo "error: the returned parts hold no complete checkpoint; nothing replaced" >&2; exit 1; }
have=$(latest runs/"$R"/checkpoints)
if [ "${FORCE:-0}" != 1 ] && [ -n "$have" ]; then
  [ "$got" -ge "$have" ] || { echo "error: returned step $got < kept step $have; nothing" \
    "replaced (FORCE=1 to take it)" >&2; exit 1; }
  a=$(head -n 1 runs/"$R"/chunks.jsonl 2>/dev/null || true)
  b=$(head -n 1 /tmp/collect_"$R"/chunks.jsonl 2>/dev/null || true)
  [ -z "$a" ] || [ "$a" = "$b" ] || { echo "error: the returned run's first chunk line" \
    "differs from runs/$R's (another run?); nothing replaced (FORCE=1 to take it)" >&2; exit 1; }
fi
rm -f .carry/"$R".tgz.* && cp "$F/$R".tgz.* .carry/ && chmod u+w .carry/"$R".tgz.*
if [ -f "$F/jaxcache.tgz" ] && gzip -t "$F/jaxcache.tgz" 2>/dev/null; then
  rm -f .carry/jaxcache.tgz; cp "$F/jaxcache.tgz" .carry/; chmod u+w .carry/jaxcache.tgz
elif [ -f "$F/jaxcache.tgz" ]; then
  echo "jaxcache.tgz is truncated: .carry/jaxcache.tgz kept" >&2
fi
rm -rf runs/"$R" && mkdir -p runs && mv /tmp/collect_"$R" runs/"$R"
if [ -f "$F/policy_$R.tgz" ] && ! gzip -t "$F/policy_$R.tgz" 2>/dev/null; then
  echo "$F/policy_$R.tgz is truncated: training/$R/policy kept" >&2
elif [ -f "$F/policy_$R.tgz" ]; then  # sent apart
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
# new chunks appended; a killed chunk's stale line that this copy extends replaced
PYTHONPATH=. python3 -c 'import sys; from shc.train import merge_chunk_lines as m
a, r = m(sys.argv[1], sys.argv[2])
print(f"{a} new chunk line(s), {r} extended, in {sys.argv[2]}")' "$src" "training/$R/log.jsonl"
n=$(grep -c . training/"$R"/log.jsonl)
if [ -f "$F/train_$R.log" ]; then
  out=bench/results/$(date -u +%F)_${CARD}_train_${R}_chunk${n}.log
  i=2  # a call that added no chunk line must not overwrite the last chunk's log
  while [ -e "$out" ]; do
    out=bench/results/$(date -u +%F)_${CARD}_train_${R}_chunk${n}_call${i}.log; i=$((i + 1))
  done
  cp "$F/train_$R.log" "$out" && chmod u+w "$out" && echo "raw log: $out"
fi
tail -n 1 training/"$R"/log.jsonl
