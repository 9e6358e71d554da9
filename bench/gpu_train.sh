#!/usr/bin/env bash
# One device call of resumable training: resume runs/$NAME (from the warm machine's
# copy, or from the carried parts in .carry/$NAME.tgz.*), train for $SECS seconds
# (SIGTERM: the trainer finishes its step, checkpoints, exports the policy), then send
# the run folder back as $OUT/$NAME.tgz.aa, .ab, ... (15 MiB parts; its policy export
# apart, as $OUT/policy_$NAME.tgz), its chunk log
# ($OUT/chunks_$NAME.jsonl: append it to training/$NAME/log.jsonl) and the JAX cache.
# Each checkpoint written while it trains is packed into $OUT as well (mirror_loop), so
# a call killed at the device's time limit still returns the run as of its last one.
# Usage on the device: source .device/prelude.sh && NAME=p3o_cbf SECS=480 bash bench/gpu_train.sh [overrides]
# VARIANT (default NAME) picks configs/g1.py:VARIANT; INIT_FROM=<run> warm-starts a new run
# from runs/<run> (unpacked from .carry/<run>.tgz.* on a fresh machine; used only when
# runs/NAME has no checkpoint yet), INIT_FROM=<folder with policy.msgpack> from a policy
# export, e.g. the committed training/<run>/policy (written with its critics here).
# EVAL_TRIALS=N runs the evaluation sweep afterwards, if time is left before the call's
# 600 s (EVAL_SCENARIOS, default all; EVAL_JOYSTICK=N adds the gait check; EVAL_NAME
# labels it; PRELUDE_S, default 40: the seconds the prelude took before this script).
# A run with neither a checkpoint nor INIT_FROM starts fresh only with FRESH=1 (a missing
# carry must not turn into a new run that collect_chunk.sh would keep). A restore that
# fails or a trainer that fails (not its SIGTERM stop) ends the call without the final
# pack, so the mirror's last good parts stay in $OUT, and with the trainer's exit code.
set -u
set -o pipefail
T0=$(date +%s)
OUT=${OUT:-/tmp/out}
NAME=${NAME:-p3o_cbf}
VARIANT=${VARIANT:-$NAME}
SECS=${SECS:-480}
case "$SECS" in ''|*[!0-9]*|0) echo "error: SECS=$SECS must be a whole number of seconds > 0" \
  "(timeout 0 would mean no limit)" >&2; exit 2 ;; esac
RUN=runs/$NAME
mkdir -p "$OUT" "$RUN"
source bench/jaxcache.sh && jaxcache_restore
restore_run() {  # $1: run name, $2: its folder. Unpacked beside it, moved in only when
  # whole: a failed unpack (a part missing) must not leave a broken checkpoint that the
  # next call on this warm machine would take for the run's own
  local st="runs/.restore_$1"
  rm -rf "$st" && mkdir -p "$st" || return 1
  if cat .carry/"$1".tgz.* | tar xz -C "$st"; then
    rm -rf "$2" && mv "$st" "$2"
  else
    rm -rf "$st"; return 1
  fi
}
if [ ! -d "$RUN/checkpoints" ] && ls .carry/"$NAME".tgz.* >/dev/null 2>&1; then
  restore_run "$NAME" "$RUN" \
    || { echo "error: restoring $RUN from .carry/$NAME.tgz.* failed (a part missing?)" >&2; exit 3; }
  echo "restored $RUN from .carry"
fi
INIT_ARGS=()
if [ -n "${INIT_FROM:-}" ] && [ -e "$INIT_FROM/policy.msgpack" ]; then
  INIT_ARGS=(--config.train.init_from="$INIT_FROM")  # a policy export (e.g. the committed one)
elif [ -n "${INIT_FROM:-}" ] && [ -d "$RUN/checkpoints" ]; then
  echo "INIT_FROM=$INIT_FROM ignored: $RUN resumes its own checkpoint"
elif [ -n "${INIT_FROM:-}" ]; then  # warm start a new run from another run (staged training)
  if [ ! -d "runs/$INIT_FROM/checkpoints" ]; then
    restore_run "$INIT_FROM" "runs/$INIT_FROM" \
      || { echo "error: restoring runs/$INIT_FROM from .carry failed" >&2; exit 3; }
    echo "restored runs/$INIT_FROM from .carry"
  fi
  INIT_ARGS=(--config.train.init_from="runs/$INIT_FROM")
fi
if [ ! -d "$RUN/checkpoints" ] && [ -z "${INIT_FROM:-}" ] && [ "${FRESH:-0}" != 1 ]; then
  echo "error: $RUN has no checkpoint (.carry/$NAME.tgz.* not carried?) and no INIT_FROM;" \
       "set FRESH=1 to start a new run" >&2
  exit 3
fi
# A warm machine's previous export must not come back as this chunk's.
case "${INIT_FROM:-}" in "$RUN/policy"*) ;; *) rm -rf "$RUN/policy" ;; esac
# While it trains, each new complete checkpoint (its shc_files.json manifest written) is
# packed and sent to $OUT as $NAME.tgz.* (with config, TensorBoard and chunk_partial.json,
# the chunk's line as of that checkpoint), and the JAX cache after the first one: a call
# killed at its time limit before the pack below still returns a resumable run
# (bench/collect_chunk.sh takes its chunk line from chunk_partial.json).
send_parts() {  # $1: a folder of $NAME.tgz.* parts; they replace those in $OUT
  local keep f
  keep=$(ls "$1")
  # copied in full under temporary names in $OUT first, then renamed one by one (each
  # rename is atomic; a kill between two renames -- a moment -- can leave a new part
  # beside an old set, which collect_chunk.sh refuses: its tar check fails first)
  for f in $keep; do cp "$1/$f" "$OUT/.$f.tmp" || return 1; done
  for f in $keep; do mv -f "$OUT/.$f.tmp" "$OUT/$f"; done
  for f in "$OUT/$NAME".tgz.*; do  # parts of an earlier, bigger pack
    [ -e "$f" ] && ! grep -qxF "$(basename "$f")" <<<"$keep" && rm -f "$f"
  done
  rm -f "$1"/*
}
mirror_pack() {  # $1: checkpoint step; stages beside $RUN, then moves the parts into $OUT
  local st=runs/.mirror_$NAME f
  rm -rf "$st" && mkdir -p "$st/run/checkpoints" "$st/parts" || return 1
  for f in config.json chunks.jsonl chunk_partial.json tb; do  # small or appended: copies
    if [ -e "$RUN/$f" ]; then cp -a "$RUN/$f" "$st/run/" || return 1; fi
  done
  cp -al "$RUN/checkpoints/$1" "$st/run/checkpoints/" 2>/dev/null \
    || cp -a "$RUN/checkpoints/$1" "$st/run/checkpoints/" || return 1  # written once: links
  [ -f "$st/run/checkpoints/$1/shc_files.json" ] || return 1
  tar czf - -C "$st/run" . | split -b 15m - "$st/parts/$NAME.tgz." || return 1
  send_parts "$st/parts" && rm -rf "$st"
}
latest_checkpoint() { ls "$RUN/checkpoints" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1; }
mirror_loop() {
  local last s cache_sent=""
  last=$(latest_checkpoint)
  while [ ! -e /tmp/mirror_stop ]; do
    sleep 10
    s=$(latest_checkpoint)
    if [ -n "$s" ] && [ "$s" != "$last" ] && [ -f "$RUN/checkpoints/$s/shc_files.json" ] \
        && mirror_pack "$s"; then
      last=$s && echo "[mirror] checkpoint $s packed into \$OUT"
      [ -z "$cache_sent" ] && jaxcache_save >/dev/null && cache_sent=1
    fi
  done
}
rm -f /tmp/mirror_stop
mirror_loop &
MIRROR_PID=$!
timeout --preserve-status -s TERM -k 90 "$SECS" python3 -m shc.train --config "configs/g1.py:$VARIANT" \
  --workdir "$RUN" --config.train.checkpoint_every_minutes=2 \
  --config.train.checkpoint_env_state=False --config.train.keep_checkpoints=1 \
  --config.train.export_critics=True \
  --config.train.num_train_steps=100000 --config.train.log_every=5 ${INIT_ARGS[@]+"${INIT_ARGS[@]}"} "$@" 2>&1 \
  | grep --line-buffered -v -i warp | tee -a "$OUT/train_$NAME.log"
rc=${PIPESTATUS[0]}
touch /tmp/mirror_stop && wait "$MIRROR_PID"  # the loop ends after its current pack
# --preserve-status: the trainer's own exit code (0 after its SIGTERM stop; a crash in
# the final checkpoint or export is not hidden behind timeout's 124)
if [ "$rc" -ne 0 ]; then
  echo "error: the trainer exited with $rc; no final pack (the mirror's parts, if any," \
       "are the last good checkpoint)" >&2
  ls -la "$OUT"
  exit "$rc"
fi
# the run folder without its export (committed in training/$NAME/policy, 6.6 MB) keeps
# .device + .carry (run parts + JAX cache) under the 64 MiB carry; the export comes back apart
rm -rf "runs/.pack_$NAME" && mkdir -p "runs/.pack_$NAME"  # staged: the mirror's parts
tar czf - -C "$RUN" --exclude=./policy . | split -b 15m - "runs/.pack_$NAME/$NAME.tgz." \
  && send_parts "runs/.pack_$NAME" && rm -rf "runs/.pack_$NAME"  # the mirror's stay till then
[ -d "$RUN/policy" ] && tar czf "$OUT/.policy_$NAME.tgz.tmp" -C "$RUN" policy \
  && mv -f "$OUT/.policy_$NAME.tgz.tmp" "$OUT/policy_$NAME.tgz"  # whole, or not there
[ -f "$RUN/chunks.jsonl" ] && cp "$RUN/chunks.jsonl" "$OUT/chunks_$NAME.jsonl"
jaxcache_save
ls -la "$OUT"
LEFT=$(( 560 - ${PRELUDE_S:-40} - ($(date +%s) - T0) ))  # of the call's 600 s, a margin kept
EVAL_SECS=${EVAL_SECS:-240}
[ "$EVAL_SECS" -gt "$LEFT" ] && EVAL_SECS=$LEFT
if [ -n "${EVAL_TRIALS:-}" ] && [ "$EVAL_SECS" -lt 60 ]; then
  echo "evaluation skipped: ${LEFT} s left of the call (set a smaller SECS)"
elif [ -n "${EVAL_TRIALS:-}" ]; then
  t0=$(date +%s)
  timeout -k 20 "$EVAL_SECS" python3 -m shc.evaluate --checkpoint "${EVAL_NAME:-P3O-CBF}=$RUN" \
    --trials "$EVAL_TRIALS" --ablation-runs "${EVAL_ABLATION:-10}" \
    --scenarios "${EVAL_SCENARIOS:-all}" --joystick "${EVAL_JOYSTICK:-0}" --out /tmp/eval_out 2>&1 \
    | grep --line-buffered -v -i warp | tee "$OUT/eval_$NAME.log"
  echo "evaluation sweep wall time (compile included): $(( $(date +%s) - t0 )) s" \
    | tee -a "$OUT/eval_$NAME.log"
  tar czf "$OUT/eval_$NAME.tgz" -C /tmp/eval_out .
fi
