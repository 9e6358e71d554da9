# Sourced by bench/gpu_*.sh: carry JAX's persistent compilation cache between device
# calls (each call gets a fresh machine; the training step alone compiles for ~2 min).
# restore: unpack .carry/jaxcache.tgz (if any) into $JAX_COMPILATION_CACHE_DIR.
# save: when this call wrote entries, pack the cache to $OUT/jaxcache.tgz if it fits one
# returned file (15 MiB), else only this call's entries (a cache keeping every code
# version's programs outgrew a file after locomotion chunk 3: 21.6 MB; the old entries
# are not hit again once the traced code changed). No new entries: nothing is sent, the
# carried cache served every program. bench/collect_chunk.sh copies it into .carry/.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-2}
# entries newer than this mark (set when this file is sourced) are this call's
JAXCACHE_MARK=${JAXCACHE_MARK:-/tmp/jaxcache.mark}
mkdir -p "$JAX_COMPILATION_CACHE_DIR" && touch "$JAXCACHE_MARK"
jaxcache_restore() {
  if [ -f .carry/jaxcache.tgz ]; then
    tar xzf .carry/jaxcache.tgz -C "$JAX_COMPILATION_CACHE_DIR" \
      && echo "jaxcache: restored $(ls "$JAX_COMPILATION_CACHE_DIR" | wc -l) entries"
  fi
}
jaxcache_save() {  # written under a temporary name, renamed when complete
  local f="$OUT/.jaxcache.tgz.tmp" new sz
  new=$(cd "$JAX_COMPILATION_CACHE_DIR" && find . -type f -newer "$JAXCACHE_MARK")
  if [ -z "$new" ]; then
    echo "jaxcache: no new entries (the carried cache served every program)"; return 0
  fi
  tar czf "$f" -C "$JAX_COMPILATION_CACHE_DIR" . 2>/dev/null || { rm -f "$f"; return 0; }
  sz=$(stat -c %s "$f")
  if [ "$sz" -gt $((15 * 1024 * 1024)) ]; then  # too big with the carried entries: new only
    (cd "$JAX_COMPILATION_CACHE_DIR" && printf '%s\n' "$new" | tar czf "$f" -T -) \
      || { rm -f "$f"; return 0; }
    sz=$(stat -c %s "$f")
  fi
  if [ "$sz" -gt $((15 * 1024 * 1024)) ]; then
    echo "jaxcache: $sz bytes, over one returned file; not sent back"; rm -f "$f"
  else
    mv -f "$f" "$OUT/jaxcache.tgz"
    echo "jaxcache: sent back $sz bytes ($(tar tzf "$OUT/jaxcache.tgz" | grep -vc '/$') entries, $(printf '%s\n' "$new" | wc -l) new)"
  fi
}
