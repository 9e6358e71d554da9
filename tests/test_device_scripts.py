"""The device-call scripts' failure paths (bench/gpu_train.sh, bench/collect_chunk.sh) and
the chunk-log merge they use, on the CPU without training: each case stops before the
trainer runs, or the trainer fails at once in a folder without configs."""

import json
import os
import subprocess
import tarfile

import pytest

from shc import train as train_lib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _gpu_train(cwd, env_vars, timeout=120):
    env = dict(os.environ, OUT=str(cwd / "out"), JAX_COMPILATION_CACHE_DIR=str(cwd / "jc"),
               JAXCACHE_MARK=str(cwd / "jc.mark"), **env_vars)
    return subprocess.run(["bash", os.path.join(REPO, "bench", "gpu_train.sh")], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def workspace(tmp_path):
    (tmp_path / "bench").symlink_to(os.path.join(REPO, "bench"))
    return tmp_path


def test_gpu_train_refuses_secs_zero(workspace):
    r = _gpu_train(workspace, {"NAME": "toy", "SECS": "0"})
    assert r.returncode == 2 and "SECS=0 must be a whole number of seconds > 0" in r.stderr
    r = _gpu_train(workspace, {"NAME": "toy", "SECS": "4.5"})
    assert r.returncode == 2


def test_a_failed_carry_restore_leaves_no_broken_checkpoint(workspace):
    """A pack missing its last part fails to unpack; the run folder must not keep the
    half-unpacked checkpoint (the next call would skip the restore and fail on it)."""
    src = workspace / "src"
    (src / "checkpoints" / "900").mkdir(parents=True)
    (src / "checkpoints" / "900" / "blob").write_bytes(os.urandom(200_000))
    (src / "config.json").write_text("{}")
    tgz = workspace / "whole.tgz"
    with tarfile.open(tgz, "w:gz") as t:
        t.add(src, arcname=".")
    data = tgz.read_bytes()
    (workspace / ".carry").mkdir()
    (workspace / ".carry" / "toy.tgz.aa").write_bytes(data[: len(data) // 2])  # ab missing
    r = _gpu_train(workspace, {"NAME": "toy", "SECS": "5"})
    assert r.returncode == 3 and "restoring runs/toy from .carry/toy.tgz.* failed" in r.stderr
    assert not (workspace / "runs" / "toy" / "checkpoints").exists()
    assert not (workspace / "runs" / ".restore_toy").exists()
    # with the whole pack carried the next call restores it
    (workspace / ".carry" / "toy.tgz.aa").write_bytes(data)
    r = _gpu_train(workspace, {"NAME": "toy", "SECS": "5"})
    assert "restored runs/toy from .carry" in r.stdout
    assert (workspace / "runs" / "toy" / "checkpoints" / "900" / "blob").exists()


def test_init_from_a_run_is_ignored_once_the_run_has_a_checkpoint(workspace):
    (workspace / "runs" / "toy" / "checkpoints" / "1").mkdir(parents=True)
    r = _gpu_train(workspace, {"NAME": "toy", "SECS": "5", "INIT_FROM": "stage1"})
    assert "INIT_FROM=stage1 ignored: runs/toy resumes its own checkpoint" in r.stdout
    assert "restoring runs/stage1" not in r.stderr and r.returncode != 3
    assert not (workspace / "runs" / "stage1").exists()


def _line(date, start, end, **kw):
    return json.dumps(dict(date=date, start_step=start, end_step=end, **kw)) + "\n"


def test_merge_chunk_lines(tmp_path):
    """New chunks are appended; a killed chunk's stale line (same date and start step)
    is replaced by a copy that reaches further, in place; nothing is duplicated."""
    dst, src = tmp_path / "log.jsonl", tmp_path / "chunks.jsonl"
    dst.write_text(_line("d0", 0, 60) + _line("d1", 60, 600, killed=True))
    src.write_text(_line("d0", 0, 60) + _line("d1", 60, 660) + _line("d2", 660, 900))
    assert train_lib.merge_chunk_lines(str(src), str(dst)) == (1, 1)
    rows = [json.loads(x) for x in dst.read_text().splitlines()]
    assert [(r["start_step"], r["end_step"]) for r in rows] == [(0, 60), (60, 660), (660, 900)]
    assert "killed" not in rows[1]
    assert train_lib.merge_chunk_lines(str(src), str(dst)) == (0, 0)  # idempotent
    # an older copy of a chunk does not shorten the line kept
    src.write_text(_line("d1", 60, 600, killed=True))
    assert train_lib.merge_chunk_lines(str(src), str(dst)) == (0, 0)
    assert len(dst.read_text().splitlines()) == 3
    # into an empty log
    new = tmp_path / "new.jsonl"
    assert train_lib.merge_chunk_lines(str(src), str(new)) == (1, 0)


def test_close_killed_chunk_keeps_the_partial_until_its_line_is_written(tmp_path, monkeypatch):
    rec = {"date": "d", "start_step": 3, "end_step": 5, "num_envs": 8, "unroll_length": 4,
           "end_env_steps": 160}
    partial = tmp_path / train_lib.CHUNK_PARTIAL
    partial.write_text(json.dumps(rec))

    def fail(path, record):
        raise OSError("disk full")

    monkeypatch.setattr(train_lib, "append_chunk_record", fail)
    with pytest.raises(OSError):
        train_lib.close_killed_chunk(str(tmp_path), 5, log=lambda s: None)
    assert partial.exists()  # the next launch appends it
