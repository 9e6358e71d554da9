"""The benchmark suite runs end to end on the CPU (``--tiny``), as the README says.

Speed itself is measured on the GPU and recorded in BENCHMARKS.md; this only checks
that every row is produced with a positive, finite throughput and the JSON is written.
"""

import json
import math

from bench import run as bench_run


def test_bench_tiny_rows(tmp_path):
    bench_run.main(["--tiny", "--only", "floor,policy", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench.json").read_text())
    names = [r["name"] for r in data["rows"]]
    assert names == ["physics floor (mjx.step x substeps)", "policy forward, LiDAR 0 rays",
                     "policy forward, LiDAR 64 rays"]
    for r in data["rows"]:
        assert "error" not in r, r
        assert r["num_envs"] == 4 and math.isfinite(r["env_steps_per_s"])
        assert r["env_steps_per_s"] > 0 and r["compile_s"] >= 0
    assert data["meta"]["backend"] == "cpu"


def test_bench_rejects_unknown_item(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="unknown --only"):
        bench_run.main(["--tiny", "--only", "floor,warp", "--out", str(tmp_path)])
