# Sourced by bench/gpu_*.sh: carry JAX's persistent compilation cache between device
# calls (each call gets a fresh machine; the training step alone compiles for ~2 min).
# restore: unpack .carry/jaxcache.tgz (if any) into $JAX_COMPILATION_CACHE_DIR.
# save: pack that folder to $OUT/jaxcache.tgz when it fits one returned file (15 MiB);
# copy it into .carry/ on the workstation to use it in the next call.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-2}
jaxcache_restore() {
  mkdir -p "$JAX_COMPILATION_CACHE_DIR"
  if [ -f .carry/jaxcache.tgz ]; then
    tar xzf .carry/jaxcache.tgz -C "$JAX_COMPILATION_CACHE_DIR" \
      && echo "jaxcache: restored $(ls "$JAX_COMPILATION_CACHE_DIR" | wc -l) entries"
  fi
}
jaxcache_save() {
  local f="$OUT/jaxcache.tgz"
  tar czf "$f" -C "$JAX_COMPILATION_CACHE_DIR" . 2>/dev/null || return 0
  local sz; sz=$(stat -c %s "$f")
  if [ "$sz" -gt $((15 * 1024 * 1024)) ]; then
    echo "jaxcache: $sz bytes, over one returned file; not sent back"; rm -f "$f"
  else
    echo "jaxcache: sent back $sz bytes ($(ls "$JAX_COMPILATION_CACHE_DIR" | wc -l) entries)"
  fi
}
