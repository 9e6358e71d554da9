"""The evaluation scenarios in C MuJoCo, trial for trial against an MJX evaluation.

``python -m shc.evaluate --out DIR`` writes every trial's outcome in MJX (the training
simulator). This runs the first ``--trials`` trials of each scenario again, same layouts
(``scenarios.trial_keys(name, seed)[i]``), through ``shc.deploy.mujoco_runner``: the ONNX
export of the same policy in C MuJoCo with the meshed Menagerie model, every contact
pair, real robot-obstacle contacts (MJX ends an episode on its own distance test) and
100 / 50 solver iterations; noise-free LiDAR and the goal speed of the evaluation, as
there. Per trial: outcome, episode time, minimum ``D_obs``, time unsafe and
uncomfortable in both simulators, and how many outcomes agree.

    python -m shc.evaluate --checkpoint P3O-CBF=training/p3o_cbf/policy --out eval/
    python -m bench.sim2sim_scenarios --checkpoint training/p3o_cbf/policy \
        --mjx-results eval/results.json --trials 5 --out s2s.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from shc.metrics import OUTCOMES

FIELDS = ("episode_time", "min_d_obs", "time_unsafe", "time_uncomfortable")


def outcome(m: dict) -> str:
    """The one outcome of a trial's metrics (``shc.metrics.outcome``'s flags)."""
    hits = [k for k in OUTCOMES if m.get(k)]
    if len(hits) != 1:
        raise ValueError(f"a trial must have exactly one outcome of {OUTCOMES}, got {hits}")
    return hits[0]


def mjx_trials(results: dict, policy: str | None, scenario: str, n: int) -> list[dict]:
    """The first ``n`` MJX trials of ``scenario`` from an ``shc.evaluate`` results JSON."""
    res = results["results"]
    policy = policy_name(results, policy)
    if scenario not in res[policy]:
        raise ValueError(f"the MJX results have no {scenario!r} trials for {policy}")
    trials = res[policy][scenario]["trials"]
    if len(trials) < n:
        raise ValueError(f"the MJX results have {len(trials)} {scenario} trials, fewer than "
                         f"--trials {n}")
    return trials[:n]


def policy_name(results: dict, policy: str | None) -> str:
    """The policy's name in an ``shc.evaluate`` results JSON (the only one by default)."""
    res = results["results"]
    if policy is None:
        if len(res) != 1:
            raise ValueError(f"the results hold {len(res)} policies ({', '.join(res)}); "
                             "name one with --policy-name")
        return next(iter(res))
    if policy not in res:
        raise ValueError(f"no policy {policy!r} in the results (has: {', '.join(res)})")
    return policy


def check_source(results: dict, policy: str, checkpoint: str) -> None:
    """Refuses to pair the MJX trials of one policy with another checkpoint."""
    src = results.get("policies", {}).get(policy, {}).get("source")
    if src is None:
        return  # results written before the source was recorded
    if os.path.realpath(src) != os.path.realpath(checkpoint):
        raise ValueError(f"the MJX results' {policy} is {src!r}, not --checkpoint "
                         f"{checkpoint!r} (paths as evaluate saw them, from this folder)")


def episode_seconds(results: dict, scenario: str) -> float | None:
    """The MJX evaluation's episode limit of ``scenario`` (``--max-steps``), in seconds;
    None when the results do not record it (the scenario's own limit)."""
    st = results["settings"]
    steps = (st.get("max_steps") or {}).get(scenario)
    return None if steps is None else int(steps) * float(st["ctrl_dt"])


def run(onnx_path: str, scenarios, trials: int, seed: int, goal_speed: float,
        log=print, seconds: dict | None = None) -> dict:
    """{scenario: [C-MuJoCo metrics of trial i]} for i < ``trials``; ``seconds``:
    {scenario: episode limit} (default: the scenario's own)."""
    from shc.deploy import mujoco_runner as mr
    from shc.deploy.policy import OnnxPolicy

    policy = OnnxPolicy(onnx_path)
    out = {}
    for name in scenarios:
        t0 = time.time()
        rows = []
        for i in range(trials):
            r = mr.MujocoRunner(policy, name, seed, goal_speed=goal_speed, lidar_noise=False,
                                trial=i)
            rows.append(r.run(seconds=(seconds or {}).get(name))["metrics"])
        out[name] = rows
        log(f"[sim2sim] {name}: {trials} C-MuJoCo trials in {time.time() - t0:.1f} s")
    return out


def markdown(mjx: dict, muj: dict) -> str:
    f = lambda v: "n/a" if v is None or not np.isfinite(v) else f"{v:.2f}"  # noqa: E731
    lines = ["| scenario | trial | MJX outcome | C MuJoCo outcome | episode s | min D_obs m | "
             "unsafe s | uncomfortable s |", "|---|---:|---|---|---|---|---|---|"]
    for name in muj:
        for i, (a, b) in enumerate(zip(mjx[name], muj[name])):
            cells = " | ".join(f"{f(a.get(k))} / {f(b.get(k))}" for k in FIELDS)
            lines.append(f"| {name} | {i} | {outcome(a)} | {outcome(b)} | {cells} |")
    agree = sum(outcome(a) == outcome(b) for n in muj for a, b in zip(mjx[n], muj[n]))
    total = sum(len(muj[n]) for n in muj)
    lines.append(f"\nOutcomes agree in {agree} of {total} trials (cells: MJX / C MuJoCo).")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.sim2sim_scenarios",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="policy export / run folder")
    ap.add_argument("--mjx-results", required=True,
                    help="results.json of python -m shc.evaluate for the same policy")
    ap.add_argument("--policy-name", default=None,
                    help="the policy's name in the results (default: the only one)")
    ap.add_argument("--scenarios", default="suspended,narrow,cluttered,dynamic,ablation")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    if a.trials < 1:
        raise SystemExit(f"error: --trials must be >= 1, got {a.trials}")
    with open(a.mjx_results) as fh:
        results = json.load(fh)
    st = results["settings"]
    names = [s for s in a.scenarios.split(",") if s]
    try:
        pname = policy_name(results, a.policy_name)
        check_source(results, pname, a.checkpoint)
        mjx = {n: mjx_trials(results, pname, n, a.trials) for n in names}
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    seconds = {n: episode_seconds(results, n) for n in names}
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    from bench.sim2sim_grid import export_checked

    with tempfile.TemporaryDirectory() as tmp:
        onnx_path, err = export_checked(a.checkpoint, tmp)
        muj = run(onnx_path, names, a.trials, int(st["seed"]), float(st["goal_speed"]), log,
                  seconds={n: v for n, v in seconds.items() if v is not None})
    md = markdown(mjx, muj)
    print(md)
    res = {"checkpoint": a.checkpoint, "mjx_results": a.mjx_results, "seed": st["seed"],
           "goal_speed": st["goal_speed"], "trials": a.trials, "episode_s": seconds,
           "export_error": err,
           "mjx": mjx, "mujoco": muj, "markdown": md}
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)
    return res


if __name__ == "__main__":
    main()
