"""Submission overhead per node, Slurm against the local executor, and the wall time of a tiny experiment on
each (run by hand on a machine with Slurm: `python benchmarks/submit_overhead.py [--nodes 8] [--skip-rank]`).

A trivial node (a pretrain node with a given checkpoint: the job starts, finds it and ends) measures what the
executor itself costs: the `submit` call (sbatch round trip vs fork/exec), and the latency from submit to the
recorded result. The tiny experiment (the demo when `orchestrate demo --quick` exists, else a 9-node rank
experiment of random-texture datasets) then gives the wall time of a whole run through each executor.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))


def trivial_tasks(base: Path, n: int, tag: str):
    import torch

    from orchestrator.running.executors.base import Task
    ckpt = base / "given.pt"
    if not ckpt.exists():
        torch.save({"model_state": {}}, ckpt)
    return [Task(key=f"{tag}{i:04d}{'0' * 12}", kind="pretrain", name=f"trivial:{i}",
                 spec={"kind": "pretrain", "model": {"name": "corr2d-s"}, "checkpoint": str(ckpt)},
                 run_dir=base / tag / f"{i:04d}", gpus=0) for i in range(n)]


def measure(executor, tasks) -> dict:
    """Submit every task at once, then wait: per-node submit time and submit→result latency."""
    submit_s, started, jobs = [], [], []
    for task in tasks:
        t0 = time.perf_counter()
        jobs.append(executor.submit(task))
        submit_s.append(time.perf_counter() - t0)
        started.append(time.perf_counter())
    latency = []
    for job, t0 in zip(jobs, started):
        res = job.result(timeout=600, poll=0.05)
        if res.get("status") != "ok":
            raise RuntimeError(f"{job.task.name} failed: {res.get('error')}")
        latency.append(time.perf_counter() - t0)
    return {"submit_ms": 1000 * statistics.median(submit_s), "latency_s": statistics.median(latency),
            "all_done_s": max(latency)}


def run_experiment(base: Path, executor: str) -> tuple[float, str]:
    """Wall time of the tiny experiment through `executor` (fresh results folder each time), and its name."""
    results = base / f"results-{executor}"
    demo = subprocess.run([sys.executable, "-m", "orchestrator", "demo", "--help"], capture_output=True).returncode == 0
    if demo:
        cmd = [sys.executable, "-m", "orchestrator", "--results", str(results), "--executor", executor, "demo",
               "--quick"]
        what = "orchestrate demo --quick"
    else:
        from orchestrator_data import tiny_experiment
        cfg = tiny_experiment(base, lease=30.0, extra={"model.args": {"max_disp": 16, "stem": 8, "feat": 16,
                                                                       "width": 8},
                                                        "executor.slurm": {"cpus_per_task": 1, "poll_s": 0.5}})
        cmd = [sys.executable, "-m", "orchestrator", "--config", str(cfg), "--results", str(results), "--executor",
               executor, "rank", "--quiet"]
        what = "9-node rank experiment"
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=str(base), capture_output=True, text=True)
    took = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return took, what


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", type=int, default=8, help="trivial nodes per executor (default 8)")
    parser.add_argument("--skip-rank", action="store_true", help="only the per-node overhead")
    args = parser.parse_args()

    from orchestrator.running.executors.local import LocalExecutor
    from orchestrator.running.executors.slurm import SlurmExecutor
    with tempfile.TemporaryDirectory(prefix="submit-overhead-") as tmp:
        base = Path(tmp)
        local = LocalExecutor(cpu_slots=args.nodes, threads=1)
        try:
            local.submit(trivial_tasks(base, 1, "warm")[0]).result(timeout=600)   # the fork server starts once
            loc = measure(local, trivial_tasks(base, args.nodes, "local"))
        finally:
            local.close()
        slurm = SlurmExecutor(base / "slurm", {"cpus_per_task": 1, "poll_s": 0.25})
        slu = measure(slurm, trivial_tasks(base, args.nodes, "slurm"))
        print(f"trivial nodes: {args.nodes} per executor, submitted at once")
        print(f"  submit call per node   local {loc['submit_ms']:8.1f} ms   slurm {slu['submit_ms']:8.1f} ms   "
              f"ratio {slu['submit_ms'] / loc['submit_ms']:.1f}x")
        print(f"  submit -> result       local {loc['latency_s']:8.2f} s    slurm {slu['latency_s']:8.2f} s    "
              f"ratio {slu['latency_s'] / loc['latency_s']:.1f}x   (median per node)")
        print(f"  all {args.nodes} done             local {loc['all_done_s']:8.2f} s    slurm {slu['all_done_s']:8.2f} s")
        if not args.skip_rank:
            t_local, what = run_experiment(base, "local")
            t_slurm, _ = run_experiment(base, "slurm")
            print(f"{what} wall time: local {t_local:.1f} s, slurm {t_slurm:.1f} s "
                  f"(ratio {t_slurm / t_local:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
