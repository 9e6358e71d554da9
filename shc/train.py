"""Training CLI: a thin host loop around the jitted training step.

    python -m shc.train --config configs/g1.py[:variant] --workdir runs/NAME \
        [--config.train.num_envs=2048 --config.agent.kappa.cbf=2.0 ...]

* ``--config.env.kind``: ``"g1"`` (``shc.envs.nav.NavEnv``, imported lazily) or
  ``"toy"`` (``shc.envs.toy.ToyEnv``).
* The workdir gets ``config.json`` (the latest accepted launch's config),
  ``checkpoints/<step>/`` (Orbax, the last ``train.keep_checkpoints``), ``tb/``
  (TensorBoard event files) and, at the end, ``policy/`` (inference export, see
  ``shc.agents.load_policy``).
* Launching again with the same workdir resumes from the latest checkpoint and
  continues exactly (same rng, env states, optimizer state, ...: N steps in one run
  equal k steps + resume + N-k steps, bit for bit on CPU). With
  ``train.checkpoint_env_state=False`` the checkpoints leave the env states out and
  the envs are reset on resume (deterministically, from the stored rng).
  ``train.num_train_steps`` may be raised on resume to train longer.
* Checkpoints every ``train.checkpoint_every_minutes`` and at the end; SIGTERM /
  SIGINT finish the current step, write a checkpoint and exit. Each launch appends
  one line to ``chunks.jsonl`` at its end; after every checkpoint the line as of that
  checkpoint waits in ``chunk_partial.json``, so a launch killed outright (SIGKILL, a
  lost machine) has its line appended, ``killed: true``, by the next launch, which
  resumes from that checkpoint (:func:`close_killed_chunk`).
* ``train.eval_hook = "module:factory"``: ``factory(env, cfg, learner)`` returns
  ``hook(state, step) -> dict[str, float]``, called every ``train.eval_every`` steps
  (results go to TensorBoard under ``eval/``). Empty: no evaluation.
* Devices: the step runs data-parallel over ``train.num_devices`` devices (0 = all;
  see :mod:`shc.parallel` and the learner's "Devices" section); ``train.num_envs`` is
  the global env count.
* Multi-host: start the same command once per host with ``SHC_COORDINATOR``,
  ``SHC_NUM_PROCESSES``, ``SHC_PROCESS_ID`` (or ``SHC_DISTRIBUTED=auto``) set;
  :func:`main` calls ``jax.distributed.initialize`` first. Every process runs the
  loop; only process 0 writes ``config.json``, logs, TensorBoard, checkpoints (see
  :mod:`shc.agents.checkpoint`) and the export. The workdir must be on a file system
  every process can read (resume reads the checkpoint on every process). Checkpoint
  and stop decisions (timer, SIGTERM on any process) are agreed across processes.
"""

from __future__ import annotations

import datetime
import importlib
import json
import math
import os
import re
import signal
import time
from typing import Any, Callable

import jax
import numpy as np

from shc import parallel


def make_env(env_cfg):
    """Instantiate the env named by ``env_cfg.kind`` ("g1" or "toy")."""
    kind = env_cfg.get("kind", "g1") if hasattr(env_cfg, "get") else "g1"
    if kind == "toy":
        from shc.envs.toy import ToyEnv

        return ToyEnv(env_cfg)
    if kind == "g1":
        from shc.envs.nav import NavEnv  # lazy: MuJoCo / the G1 model only when needed

        return NavEnv(env_cfg)
    raise ValueError(f"unknown env.kind {kind!r}; expected 'g1' or 'toy'")


def make_eval_hook(cfg, env, learner) -> Callable[[Any, int], dict] | None:
    """The evaluation hook named by ``train.eval_hook`` ("module:factory"), or None."""
    spec = str(cfg.train.get("eval_hook", "") or "")
    if not spec:
        return None
    if ":" not in spec:
        raise ValueError(f"train.eval_hook={spec!r} must look like 'package.module:factory'")
    mod, fn = spec.split(":", 1)
    return getattr(importlib.import_module(mod), fn)(env, cfg, learner)


def peak_memory_gib() -> float | None:
    """Peak device memory of this process so far (GPU backends report it), GiB."""
    try:
        b = (jax.local_devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
    except Exception:  # noqa: BLE001 - not every backend reports memory
        return None
    return None if b is None else b / 2**30


def _fmt_time(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    return str(datetime.timedelta(seconds=int(max(seconds, 0))))


def _progress_line(step, total, env_steps, sps, eta, m, cost_names) -> str:
    def g(key):
        v = m.get(key)
        return float("nan") if v is None else float(v)

    rate = f"{sps:,.0f} steps/s" if math.isfinite(sps) else "? steps/s"  # no window yet
    parts = [f"step {step}/{total}", f"env steps {env_steps:,}", rate,
             f"ETA {_fmt_time(eta)}", f"reward {g('rollout/reward'):.4f}",
             f"ep.return {g('episode/return'):.3f}"]
    costs = " ".join(f"{n} {g('rollout/cost/' + n):.4f}" for n in cost_names)
    if costs:
        parts.append("cost " + costs)
    if "episode_end/success" in m:
        parts.append(f"success {g('episode_end/success'):.2f}")
    if m.get("episode_end/joystick", 0) > 0:  # falls of the joystick episodes' ends
        parts.append(f"joystick falls "
                     f"{g('episode_end/joystick_fall') / g('episode_end/joystick'):.2f}")
    if m.get("episode_end/blocked", 0) > 0:  # goals reached past an obstacle on the line
        parts.append(f"blocked success "
                     f"{g('episode_end/blocked_success') / g('episode_end/blocked'):.2f}")
    return " | ".join(parts)


# Metrics of the chunk log (``<workdir>/chunks.jsonl``): the last logged value of each.
CHUNK_METRICS = ("rollout/reward", "episode/return", "episode/length", "episode_end/success",
                 "episode_end/collision", "episode_end/fall", "episode_end/joystick",
                 "episode_end/joystick_fall", "episode_end/blocked",
                 "episode_end/blocked_success", "curriculum/level_mean",
                 "curriculum/success_rate", "train/action_std", "train/learning_rate",
                 "critic/value_ev")


def commit_id(cwd: str | None = None) -> str:
    """The commit being run: ``SHC_COMMIT`` (set by the device scripts: a copied tree's
    .git can be stale), else ``git rev-parse`` of the repository holding ``cwd`` (default:
    this package) with ``+dirty`` appended when tracked files differ from that commit
    (uncommitted edits, or a stale .git under a newer tree), else "". Raises ValueError
    when ``SHC_COMMIT`` is set but is no commit id (7-40 hex digits, optionally
    ``+dirty``): a literal ``$(git rev-parse HEAD)`` or a typo would be recorded as-is."""
    if os.environ.get("SHC_COMMIT"):
        sha = os.environ["SHC_COMMIT"].strip()
        if not re.fullmatch(r"[0-9a-f]{7,40}(\+dirty)?", sha):
            raise ValueError(f"SHC_COMMIT={sha!r} is not a commit id (7-40 hex digits)")
        return sha
    import subprocess

    cwd = cwd or os.path.dirname(os.path.abspath(__file__))
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=cwd, timeout=10).stdout.strip()
        if sha and subprocess.run(["git", "diff", "--quiet", "HEAD"], capture_output=True,
                                  cwd=cwd, timeout=30).returncode == 1:
            sha += "+dirty"
        return sha
    except Exception:  # noqa: BLE001
        return ""


def check_switched_off_scales(cfg) -> None:
    """Raises ValueError for an ``env.reward_scales.<term>`` changed from its default
    while the term's switch (``env.comfort_rewards`` / ``env.reward_shaping``) is off:
    the env zeroes such a term, so the override would be dropped silently. (A launch
    check: the env itself takes any saved config.)"""
    env = cfg.get("env")
    if env is None or "reward_scales" not in env:
        return  # e.g. the toy env
    from shc.envs import rewards

    default = rewards.default_scales()
    for switch, group in (("comfort_rewards", rewards.COMFORT),
                          ("reward_shaping", rewards.SHAPING)):
        if switch not in env or env[switch]:
            continue
        for n in group:
            v = env.reward_scales.get(n)
            if v is not None and float(v) != float(default.get(n, 0.0)):
                raise ValueError(f"env.reward_scales.{n}={v} has no effect: "
                                 f"env.{switch}=False zeroes it (set env.{switch}=True)")


def append_chunk_record(path: str, record: dict) -> None:
    """Append one JSON line to the run's chunk log (append-only: one line per call of
    :func:`train`, i.e. per training chunk)."""
    line = json.dumps(record, sort_keys=True) + "\n"
    with open(path, "a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


CHUNK_PARTIAL = "chunk_partial.json"  # this chunk's line as of its last checkpoint


def _chunk_key(record: dict) -> tuple:
    """What identifies a chunk's line: (date, start_step)."""
    return (record.get("date"), record.get("start_step"))


def merge_chunk_lines(src: str, dst: str) -> tuple[int, int]:
    """Bring the chunk lines of ``src`` (a run's ``chunks.jsonl``) into ``dst`` (the
    committed ``training/<run>/log.jsonl``); returns (appended, replaced).

    A chunk is keyed by (date, start_step). A new key is appended. A key ``dst`` has
    with a smaller ``end_step`` replaces that line in place: a killed call sent back the
    run as of an older checkpoint than the warm machine kept, and the next call's copy
    of the same chunk reaches further (without this the log skipped the steps between).
    Anything else of ``src`` is in ``dst`` already. ``dst`` is rewritten whole
    (``checkpoint.atomic_write``) when a line is replaced."""
    from shc.agents.checkpoint import atomic_write

    with open(dst) if os.path.exists(dst) else open(os.devnull) as f:
        have = [x for x in f if x.strip()]
    index = {_chunk_key(json.loads(x)): i for i, x in enumerate(have)}
    appended, replaced = [], 0
    with open(src) as f:
        for x in f:
            if not x.strip():
                continue
            r = json.loads(x)
            line = x if x.endswith("\n") else x + "\n"
            i = index.get(_chunk_key(r))
            if i is None:
                index[_chunk_key(r)] = len(have) + len(appended)
                appended.append(line)
            elif i < len(have) and int(json.loads(have[i]).get("end_step", -1)) < int(
                    r.get("end_step", -1)):
                have[i], replaced = line, replaced + 1
    if replaced:
        atomic_write(dst, "".join(have + appended))
    elif appended:
        with open(dst, "a") as f:
            f.writelines(appended)
    return len(appended), replaced


def close_killed_chunk(workdir: str, resumed_step: int | None, log=print) -> dict | None:
    """Append the line of a chunk that was killed before its end to ``chunks.jsonl``.

    :func:`train` writes its chunk's line, as of the checkpoint just saved, to
    ``<workdir>/chunk_partial.json`` after every save and removes it at the end. A chunk
    killed in between (a device call's time limit, SIGKILL, a lost machine) leaves it
    behind; the next launch resumes from that checkpoint and appends the line here,
    marked ``killed: true``, so the log keeps one line per chunk with contiguous steps.
    ``end_step`` is set to the checkpoint resumed from (``resumed_step``) if the two
    differ (a kill while the checkpoint of the line's step was written), with a ``note``
    saying so."""
    path = os.path.join(workdir, CHUNK_PARTIAL)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        rec = json.load(f)
    if resumed_step is None:
        os.remove(path)
        log(f"{path}: a killed chunk's line without any checkpoint to resume; dropped")
        return None
    rec["killed"] = True
    if rec.get("end_step") != resumed_step:
        rec["note"] = (f"killed while writing the checkpoint of step {rec.get('end_step')}: "
                       "end_step corrected to the checkpoint resumed from")
        rec["end_step"] = int(resumed_step)
        rec["end_env_steps"] = int(resumed_step) * int(rec["num_envs"]) * int(rec["unroll_length"])
    log_path = os.path.join(workdir, "chunks.jsonl")
    have = set()
    if os.path.exists(log_path):
        with open(log_path) as f:
            have = {_chunk_key(json.loads(x)) for x in f if x.strip()}
    if _chunk_key(rec) not in have:
        append_chunk_record(log_path, rec)
        log(f"the previous chunk (steps {rec['start_step']} -> {rec['end_step']}) was killed "
            "before its end: its line, as of that checkpoint, appended to chunks.jsonl")
    # Removed after the append: a kill in between leaves the partial, which the next
    # launch finds already appended (same key, no second line) -- never neither.
    os.remove(path)
    return rec


class _StopFlag:
    """SIGTERM / SIGINT handler: ask the loop to checkpoint and stop."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        if threading_is_main():
            for s in (signal.SIGTERM, signal.SIGINT):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        del frame
        self.signum = signum
        # A second signal falls back to the previous behaviour (e.g. KeyboardInterrupt).
        signal.signal(signum, self._old.get(signum, signal.SIG_DFL))

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


def env_config_changes(source: str, env_cfg) -> list[str]:
    """``"key: saved -> now"`` for each env config leaf (dotted key) that differs between
    the config saved with ``source`` (a run folder's ``config.json`` or an export's
    ``policy.json``, as :func:`shc.evaluate.find_config_json` finds it without opening
    Orbax checkpoints: only process 0 calls this) and ``env_cfg``;
    ``[]`` if ``source`` has no saved config. A key only one side has shows ``(absent)``
    on the other (a config written before the key existed)."""
    from shc.evaluate import find_config_json

    saved = find_config_json(source, read_checkpoints=False)
    if not saved or not isinstance(saved.get("env"), dict):
        return []

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[prefix + k] = v
        return out

    def norm(d):  # as JSON holds it: tuples are lists
        return json.loads(json.dumps(d, default=str))

    old, new = flat(norm(saved["env"])), flat(norm(env_cfg.to_dict()))
    absent = "(absent)"
    return [f"{k}: {old.get(k, absent)!r} -> {new.get(k, absent)!r}"
            for k in sorted(set(old) | set(new))
            if k not in old or k not in new or old[k] != new[k]]


def _warn_env_changes(log, changes: list[str], against: str) -> None:
    if changes:  # the run's reward, costs or layouts may change
        log(f"warning: the env config differs from {against} in {len(changes)} key(s): "
            + "; ".join(changes))


def threading_is_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _resumed_learning_rate(state, cfg, log):
    """The learning rate of a resumed or continued run. The checkpoint (or the export's
    run state) holds it (optax's injected hyperparameter): with
    ``agent.lr_schedule="constant"`` the config's ``agent.learning_rate`` replaces it
    (an override on resume applies); with the KL-adaptive schedule it is state and
    continues, which the log says."""
    hp = getattr(state.opt_state, "hyperparams", None)
    if not hp or "learning_rate" not in hp:
        return state
    old = hp["learning_rate"]
    was = float(parallel.to_host(old))
    want = float(cfg.agent.learning_rate)
    if str(cfg.agent.get("lr_schedule", "constant")) != "constant":
        log(f"learning rate continues at {was:.3g} (KL-adaptive: agent.learning_rate="
            f"{want:g} is only where a new run starts)")
        return state
    if np.float32(was) == np.float32(want):
        return state
    log(f"learning rate from the config: {want:g} (the checkpoint's: {was:g})")
    new = parallel.put(np.asarray(want, dtype=old.dtype), old.sharding)
    return state.replace(opt_state=state.opt_state._replace(
        hyperparams={**hp, "learning_rate": new}))


def train(cfg, workdir: str, log: Callable[[str], None] = print):
    """Run (or resume) training in ``workdir``; returns the final TrainState.

    Multi-process (after ``jax.distributed.initialize``): every process calls it; only
    process 0 logs and writes files."""
    from shc.agents import checkpoint as ckpt_lib
    from shc.agents import networks as nets_lib
    from shc.agents.learner import make_learner

    t = cfg.train
    main_proc = parallel.is_main_process()
    if not main_proc:
        log = lambda s: None  # noqa: E731 - process 0 reports for everyone
    workdir = os.path.abspath(workdir)
    commit = commit_id() if main_proc else ""  # a malformed SHC_COMMIT fails here
    # the warm-start flags, checked before anything is compiled or written
    init_continue = bool(t.get("init_continue", False))
    if init_continue and not str(t.get("init_from", "")):
        raise ValueError("train.init_continue=True needs train.init_from (the run to continue)")
    std_floor = float(t.get("init_std_floor", 0.0))
    if std_floor < 0:
        raise ValueError(f"train.init_std_floor must be >= 0 (0: off), got {std_floor}")
    if std_floor and not str(t.get("init_from", "")):
        raise ValueError("train.init_std_floor needs train.init_from (the policy whose action "
                         "std it raises)")
    if std_floor:  # the range check of raise_action_std, before anything is compiled
        nets_lib.raise_action_std({"log_std": np.zeros(1, np.float32)}, std_floor)
    check_switched_off_scales(cfg)
    if str(t.get("init_from", "")) and not os.path.isdir(str(t.init_from)):
        raise ckpt_lib.CheckpointError(f"train.init_from={str(t.init_from)!r}: no such folder")
    # what a resumed run's env config changes against its previous launch (said below)
    resume_changes = (env_config_changes(workdir, cfg.env) if main_proc and os.path.isfile(
        os.path.join(workdir, "config.json")) else [])
    if main_proc:
        os.makedirs(workdir, exist_ok=True)
    parallel.sync("shc_train_workdir")
    env = make_env(cfg.env)
    learner = make_learner(env, cfg)
    B, T = int(t.num_envs), int(t.unroll_length)
    D = learner.num_devices
    log(f"devices: {D} x {jax.devices()[0].platform} ({jax.process_count()} process(es)), "
        f"{B} envs = {B // D} per device")
    ckpt = ckpt_lib.Checkpointer(os.path.join(workdir, "checkpoints"),
                                 max_to_keep=int(t.keep_checkpoints),
                                 include_env_state=bool(t.checkpoint_env_state))
    key = jax.random.PRNGKey(int(t.seed))
    init_from = ""  # "<source checkpoints>@<step>" when a new run warm-starts
    if ckpt.latest_step() is not None:
        template = jax.eval_shape(learner.init, key)
        state = ckpt.restore(template, cfg, learner.spec, shardings=learner.state_shardings)
        if state.rollout is None:
            k = jax.random.fold_in(state.rng, 0x5E5E7)  # does not advance state.rng
            state = state.replace(rollout=learner.init_rollout(k, state.curriculum))
            log(f"resumed from step {int(state.train_steps)} (envs re-reset: the checkpoint "
                "has no env state)")
        else:
            log(f"resumed from step {int(state.train_steps)}")
        state = _resumed_learning_rate(state, cfg, log)
        _warn_env_changes(log, resume_changes, "this run's last launch")
        if str(t.get("init_from", "")):
            log(f"warning: train.init_from={t.init_from} ignored: this workdir resumes its own "
                f"checkpoint (init_from, init_continue and init_std_floor act on a new run)")
    else:
        state = learner.init(key)
        log(f"initialized {cfg.get('variant', '')} run: {B} envs x {T} steps, "
            f"algo {cfg.agent.algo}, costs {learner.cost_names}")
        if str(t.get("init_from", "")):
            state, report = ckpt_lib.warm_start(state, str(t.init_from), learner.spec,
                                                continue_run=init_continue)
            init_from = f"{report['source']}@{report['step']}"
            log(f"parameters and normalizer from {init_from}: {report['copied']} leaves "
                f"copied, {len(report['fresh'])} kept fresh"
                + (f" ({', '.join(report['fresh'][:6])}{' ...' if len(report['fresh']) > 6 else ''})"
                   if report["fresh"] else ""))
            if init_continue:
                log(f"continuing that run at train step {int(state.train_steps)} "
                    f"({len(report['continued'])} run leaves: counters, learning rate, "
                    "Lagrange multipliers, curriculum statistics; Adam's moments and the "
                    "envs fresh)")
                warmup = int(cfg.agent.get("critic_warmup_steps", 0))
                if warmup > 0 and int(state.train_steps) >= warmup:
                    raise ValueError(
                        f"agent.critic_warmup_steps={warmup} counts from train step 0, and "
                        f"train.init_continue=True continues {init_from} at step "
                        f"{int(state.train_steps)}: the actor would never be held. Set it "
                        f"to {int(state.train_steps)} + the warm-up wanted, or 0")
                state = _resumed_learning_rate(state, cfg, log)  # as on an exact resume
                _warn_env_changes(log, env_config_changes(str(t.init_from), cfg.env),
                                  "the run being continued")
            if std_floor > 0:
                before = float(np.mean(np.exp(state.params["log_std"])))
                params, raised = nets_lib.raise_action_std(state.params, std_floor)
                old = state.params["log_std"]  # placed as before (any device count)
                params["log_std"] = parallel.put(np.asarray(params["log_std"]), old.sharding)
                state = state.replace(params=params)
                log(f"action std floor {std_floor:g}: {int(raised)} of "
                    f"{params['log_std'].size} stds raised (mean {before:.3f} -> "
                    f"{float(np.mean(np.exp(params['log_std']))):.3f})")

    if main_proc:
        # this launch's config, written once the resume or warm start has accepted it (a
        # refused launch leaves the run's config.json as its last accepted launch wrote it)
        ckpt_lib.atomic_write(os.path.join(workdir, "config.json"),
                               json.dumps(ckpt_lib.config_to_dict(cfg), indent=2).encode())
        close_killed_chunk(workdir, ckpt.latest_step(), log)
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(os.path.join(workdir, "tb"))
    else:
        writer = _NullWriter()
    eval_hook = make_eval_hook(cfg, env, learner)
    total = int(t.num_train_steps)
    step = int(state.train_steps)
    start_step = step
    log_every = max(int(t.log_every), 1)
    eval_every = int(t.get("eval_every", 0))
    ckpt_every_s = float(t.checkpoint_every_minutes) * 60.0
    last_ckpt_t = time.time()
    last_saved = step if ckpt.latest_step() == step else None
    win_t, win_step = time.time(), step
    t_start = time.time()
    first_step_s, sps_windows, last_m = None, [], {}
    partial_path = os.path.join(workdir, CHUNK_PARTIAL)

    def chunk(end_step: int, *, stopped_by_signal: bool, killed: bool) -> dict:
        """This chunk's line of ``chunks.jsonl`` as of ``end_step``."""
        mem = peak_memory_gib()
        rec = {"date": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t_start)),
               "variant": cfg.get("variant", ""), "commit": commit,
               "device": f"{D} x {jax.devices()[0].device_kind}", "jax": jax.__version__,
               "num_envs": B, "unroll_length": T,
               "start_step": start_step, "end_step": end_step,
               "start_env_steps": start_step * B * T, "end_env_steps": end_step * B * T,
               "wall_s": round(time.time() - t_start, 1),
               "first_step_s": None if first_step_s is None else round(first_step_s, 1),
               # median of the logged windows (the first starts after compilation)
               "env_steps_per_s": (round(sorted(sps_windows)[len(sps_windows) // 2])
                                   if sps_windows else None),
               "peak_mem_gib": None if mem is None else round(mem, 2),
               "stopped_by_signal": stopped_by_signal, "killed": killed,
               "init_from": init_from, "init_continue": bool(init_from) and init_continue,
               "init_std_floor": std_floor if init_from else 0.0}
        per_cost = tuple(f"{k}/{n}" for n in learner.cost_names
                         for k in ("rollout/cost", "critic/cost_value_ev"))
        for k in CHUNK_METRICS + per_cost:
            v = last_m.get(k)
            rec[k] = round(v, 5) if v is not None and math.isfinite(v) else None
        return rec

    def save(at: int) -> None:
        """This chunk's line as of step ``at`` (kept if the chunk is killed), then the
        checkpoint. The line comes first: a chunk killed while its checkpoint is written
        still leaves a line, whose ``end_step`` the next launch corrects to the checkpoint
        it resumes from (:func:`close_killed_chunk`)."""
        if main_proc:
            ckpt_lib.atomic_write(partial_path, json.dumps(
                chunk(at, stopped_by_signal=False, killed=True), sort_keys=True).encode())
        ckpt.save(at, state, cfg, learner.spec)
        log(f"checkpoint at step {at}")

    with _StopFlag() as stop:
        stopped = False
        while step < total and not stopped:
            state, metrics = learner.train_step(state)
            step += 1
            if step == start_step + 1:
                jax.block_until_ready(metrics)
                mem = peak_memory_gib()
                first_step_s = time.time() - t_start
                log(f"first step (incl. compile) took {first_step_s:.1f}s"
                    + ("" if mem is None else f", peak device memory {mem:.2f} GiB"))
                win_t, win_step = time.time(), step
                last_ckpt_t = time.time()  # the checkpoint clock starts after compilation
            if step % log_every == 0 or step == total:
                m = {k: float(v) for k, v in parallel.to_host(metrics).items()}
                now = time.time()
                dt = max(now - win_t, 1e-9)
                sps = (step - win_step) * B * T / dt if step > win_step else float("nan")
                eta = (total - step) * dt / (step - win_step) if step > win_step else float("nan")
                if math.isfinite(sps):
                    sps_windows.append(sps)
                last_m = m
                win_t, win_step = now, step
                log(_progress_line(step, total, step * B * T, sps, eta, m, learner.cost_names))
                for k, v in m.items():
                    if math.isfinite(v):
                        writer.add_scalar(k, v, step)
                if math.isfinite(sps):
                    writer.add_scalar("perf/env_steps_per_s", sps, step)
                mem = peak_memory_gib()
                if mem is not None:
                    writer.add_scalar("perf/peak_mem_gib", mem, step)
                writer.add_scalar("perf/env_steps", step * B * T, step)
                writer.flush()
            if eval_hook is not None and eval_every > 0 and step % eval_every == 0:
                for k, v in (eval_hook(state, step) or {}).items():
                    writer.add_scalar(f"eval/{k}", float(v), step)
                writer.flush()
            # Decisions agreed by all processes (saving is collective): a signal on any
            # process stops every process; the timer of any process triggers a save.
            stopped, save_now = parallel.any_process(stop.signum is not None,
                                                     time.time() - last_ckpt_t >= ckpt_every_s)
            if save_now and not stopped:
                save(step)
                last_ckpt_t, last_saved = time.time(), step
        if stopped:
            why = (f"signal {stop.signum}" if stop.signum is not None
                   else "a signal on another process")
            log(f"received {why}: writing a checkpoint and stopping")
        if last_saved != step:
            save(step)
    critics = bool(t.get("export_critics", False))  # the run's committed copy: with its
    # schedule too, so a run can continue from it (train.init_continue); run_leaves
    # gathers the per-env curriculum, a collective: every process calls it
    run_state = (ckpt_lib.run_leaves(state)
                 if critics and bool(t.get("export_policy", True)) else None)
    if bool(t.get("export_policy", True)) and main_proc:
        ckpt_lib.export_policy(os.path.join(workdir, "policy"), state.params, state.normalizer,
                               cfg, learner.spec, critics=critics, step=step,
                               run_state=run_state)
    writer.close()
    if main_proc and step > start_step:
        append_chunk_record(os.path.join(workdir, "chunks.jsonl"),
                            chunk(step, stopped_by_signal=bool(stopped), killed=False))
    if main_proc and os.path.exists(partial_path):
        os.remove(partial_path)
    return state


class _NullWriter:
    """TensorBoard stand-in on processes other than 0."""

    def add_scalar(self, *args, **kwargs):
        pass

    def flush(self):
        pass

    def close(self):
        pass


def main(argv):
    del argv
    from absl import flags, logging

    from shc.agents import checkpoint as ckpt_lib

    parallel.initialize_distributed()  # before anything touches a device
    logging.set_verbosity(logging.WARNING)  # orbax logs every file operation at INFO

    cfg = flags.FLAGS.config
    try:
        cfg.keys()  # a config file that failed to load raises its error here
    except OSError as e:
        raise SystemExit(f"error: --config: {e}") from None
    if not flags.FLAGS.workdir:
        raise SystemExit("--workdir is required")
    try:
        train(cfg, flags.FLAGS.workdir, log=lambda s: print(s, flush=True))
    except (ckpt_lib.CheckpointError, ValueError) as e:
        # an incompatible / unreadable checkpoint to resume or warm start from, or a
        # config the run cannot take (the messages name the key); SHC_TRACEBACK=1 shows
        # where it was raised
        if os.environ.get("SHC_TRACEBACK"):
            raise
        raise SystemExit(f"error: {e}") from None


def _define_flags():
    from absl import flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file("config", None, "config file, e.g. configs/g1.py:toy")
    flags.DEFINE_string("workdir", None, "run directory (checkpoints, TensorBoard, config)")
    flags.mark_flags_as_required(["config", "workdir"])


def override_error(argv, e: Exception) -> str | None:
    """The message for a ``--config.<key>=...`` override naming a key the config lacks
    (ml_collections raises a KeyError / AttributeError naming only the last part)."""
    while e.args and isinstance(e.args[0], Exception):  # AttributeError(KeyError(...))
        e = e.args[0]
    text = e.args[0] if e.args and isinstance(e.args[0], str) else str(e)
    name, _, hint = text.partition("\n")
    name = name.strip("'\"")
    for arg in argv[1:]:
        if not arg.startswith("--config."):
            continue
        key = arg[len("--config."):].split("=", 1)[0]
        if name in key.split("."):
            return (f"error: {arg}: the config has no key {key!r}"
                    + (f" ({hint.strip()})" if hint.strip() else ""))
    return None


def _parse_flags(argv):
    """absl's flag parsing, with a bad ``--config.<key>`` override as a one-line error."""
    from absl import app

    for arg in argv[1:]:  # the label would say one variant while the contents are another's
        if arg.split("=", 1)[0] == "--config.variant":
            raise SystemExit(f"error: {arg}: the variant is chosen by the config argument "
                             "(--config=configs/g1.py:<variant>), not overridden")
    try:
        return app.parse_flags_with_usage(argv)
    except (KeyError, AttributeError) as e:  # what ml_collections raises for such a key
        msg = override_error(argv, e)
        if msg is None:
            raise
        raise SystemExit(msg) from None


if __name__ == "__main__":
    from absl import app

    parallel.initialize_distributed()  # before the config file (and anything else) runs
    _define_flags()
    app.run(main, flags_parser=_parse_flags)
