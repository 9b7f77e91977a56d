"""The Slurm executor against a real cluster (`.ci/slurm-single-node.sh`): every node a real Slurm job, results
equal to the local executor's, an outside scancel requeued and resumed from the checkpoint, a killed
orchestrator re-attaching without submitting twice, `orchestrate cancel` / Ctrl-C, failures with their Slurm log,
DDP ranks and fake GPUs reaching the job. The option parsing and the SQLite-on-NFS refusal need no cluster."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

import pytest

from orchestrator_data import tiny_experiment

from orchestrator.running.executors import slurm
from orchestrator.store.engine import run_folder
from stereo.errors import StereoError

SMALL_MODEL = {"max_disp": 16, "stem": 8, "feat": 16, "width": 8}


# ------------------------------------------------------------------------------------------------ helpers

def experiment(base: Path, *, pre_iters: int = 2, slurm_block: dict | None = None, **kw) -> Path:
    """A 4-node experiment (pretrain, one fine-tune, two evaluations) with a small model, for Slurm."""
    block = {"cpus_per_task": 1, "poll_s": 0.5, "time": 30, **(slurm_block or {})}
    extra = {"model.args": dict(SMALL_MODEL), "executor.slurm": block, "schedule.pretrain.iters": pre_iters,
             "schedule.pretrain.checkpoint_every": 10, **kw.pop("extra", {})}
    kw.setdefault("lease", 30.0)
    return tiny_experiment(base, train=("alpha",), benchmarks=(("bench1", "eth3d"),), extra=extra, **kw)


def orchestrate(*args: str, cwd: Path, **popen) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "orchestrator", *args], cwd=str(cwd), env=env,
                            start_new_session=True, **popen)


def run_cli(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], cwd=str(cwd), env=env, capture_output=True,
                          text=True, timeout=timeout)


def slurm_jobs(workdir: Path | None, since: float, name: str | None = None) -> list[dict]:
    """Every Slurm job submitted from `workdir` (or named `name`) since `since` (sacct: the cluster's record)."""
    start = datetime.fromtimestamp(since - 5).strftime("%Y-%m-%dT%H:%M:%S")
    out = subprocess.run(["sacct", "-n", "-X", "-P", "-S", start, "-o", "JobID,JobName%60,State,WorkDir%300"],
                         capture_output=True, text=True, check=True).stdout
    rows = []
    for line in out.splitlines():
        jid, name_, state, wd = line.split("|")
        if (workdir is None or Path(wd) == workdir) and name in (None, name_):
            rows.append({"id": jid, "name": name_, "state": state.split()[0]})
    return rows


def wait_until(condition, timeout: float, what: str, poll: float = 0.25):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def node_of(store, kind: str):
    return next(n for n in store.nodes() if n.kind == kind)


def store_of(results: Path):
    from orchestrator.store import Store
    return Store(f"sqlite:///{results / 'experiments.db'}", create=False)


def pretrain_key(cfg: Path) -> str:
    from orchestrator.config import load_config
    from orchestrator.planning.plan import Planner
    return Planner(load_config(cfg)).pretrain().key


def running_job(run_dir: Path, timeout: float = 120) -> str:
    """Wait until the run folder names a Slurm job that Slurm reports RUNNING; returns its id."""
    def check():
        jid = slurm.read_job_id(run_dir)
        return jid if jid and slurm.sacct_state(jid) == "RUNNING" else None
    return wait_until(check, timeout, f"a running Slurm job for {run_dir.name}")


def run_pretrain_only(cfg: Path, results: Path, on_start=None):
    """Run just the pretrain node of `cfg` through the Slurm executor, in this process (the scheduler and
    store as `orchestrate` uses them); returns (report, store)."""
    from orchestrator.config import load_config
    from orchestrator.planning.plan import Plan, Planner
    from orchestrator.running.scheduler import execute
    from orchestrator.running.session import open_store, register_experiment
    config = load_config(cfg, results_dir=results, executor="slurm")
    plan = Plan()
    plan.add(Planner(config).pretrain())
    store = open_store(config)
    report = execute(config, store, plan, register_experiment(store, config), display=False)
    return report, store


# ------------------------------------------------------------------------------------------------ no cluster needed

def test_options_are_validated_with_the_key_named():
    with pytest.raises(StereoError, match="unknown key.*partiton"):
        slurm.check_options({"partiton": "gpu"})
    with pytest.raises(StereoError, match="executor.slurm.gpus"):
        slurm.check_options({"gpus": "eight"})
    with pytest.raises(StereoError, match="executor.slurm.time"):
        slurm.check_options({"time": "soon"})
    with pytest.raises(StereoError, match="executor.slurm.sbatch"):
        slurm.check_options({"sbatch": [3]})
    opts = slurm.check_options({"time": "1-02:30:00", "eval_time": "00:10:30", "setup": "module load cuda"})
    assert opts["time"] == 24 * 60 + 2 * 60 + 30
    assert opts["eval_time"] == 11          # seconds round up to a whole minute
    assert opts["setup"] == ["module load cuda"]


def test_sbatch_lines_become_submitit_parameters():
    assert slurm._sbatch_pairs(["--exclusive", "#SBATCH --mail-type=FAIL", "--comment stereo run"]) == {
        "exclusive": "", "mail_type": "FAIL", "comment": "stereo run"}


def _task(kind: str, gpus: int = 1) -> "slurm.Task":
    return slurm.Task(key="0123456789abcdef", kind=kind, name=f"{kind}:X", spec={}, run_dir=Path("/tmp/x"), gpus=gpus)


def test_training_and_evaluation_parameters():
    ex = object.__new__(slurm.SlurmExecutor)   # parameters() needs the options only, not a cluster
    ex.options = slurm.check_options({"partition": "gpu", "eval_partition": "cheap", "account": "vision",
                                      "qos": "high", "gpus": 8, "nodes": 2, "cpus_per_gpu": 6, "mem": "256G",
                                      "time": "2-00:00:00", "eval_time": 30, "constraint": "a100",
                                      "sbatch": ["--exclusive"], "setup": ["module load cuda/12"]})
    train = ex.parameters(_task("finetune"))
    assert train == {"name": "sa-finetune-01234567", "timeout_min": 2880, "nodes": 2, "slurm_signal_delay_s": 120,
                     "slurm_partition": "gpu", "slurm_account": "vision", "slurm_qos": "high",
                     "slurm_constraint": "a100", "slurm_mem": "256G", "gpus_per_node": 8, "tasks_per_node": 8,
                     "cpus_per_task": 6, "slurm_setup": ["module load cuda/12"],
                     "slurm_additional_parameters": {"exclusive": ""}}
    ev = ex.parameters(_task("evaluate"))
    assert (ev["slurm_partition"], ev["nodes"], ev["gpus_per_node"], ev["tasks_per_node"], ev["timeout_min"]) == \
        ("cheap", 1, 1, 1, 30)
    ex.options = slurm.check_options({"cpus_per_task": 3})
    cpu = ex.parameters(_task("pretrain", gpus=0))
    assert "gpus_per_node" not in cpu and cpu["cpus_per_task"] == 3 and cpu["tasks_per_node"] == 1


MOUNTS = """\
/dev/sda1 / ext4 rw,relatime 0 0
server:/export/home /home nfs4 rw,vers=4.2 0 0
/dev/sdb1 /home/user/local ext4 rw 0 0
lustre@tcp:/scratch /scratch lustre rw 0 0
"""


def test_filesystem_type_takes_the_longest_mount_point():
    assert slurm.filesystem_type(Path("/home/user/x.db"), MOUNTS) == "nfs4"
    assert slurm.filesystem_type(Path("/home/user/local/x.db"), MOUNTS) == "ext4"
    assert slurm.filesystem_type(Path("/scratch/run/x.db"), MOUNTS) == "lustre"
    assert slurm.filesystem_type(Path("/tmp/x.db"), MOUNTS) == "ext4"


def test_sqlite_on_a_network_file_system_is_refused():
    with pytest.raises(StereoError, match="network file system.*PostgreSQL"):
        slurm.refuse_sqlite_on_network_fs("sqlite:////home/user/results/experiments.db", mounts=MOUNTS)
    with pytest.raises(StereoError, match=r"\(lustre\)"):
        slurm.refuse_sqlite_on_network_fs("sqlite:////scratch/e.db", fstype="lustre")
    slurm.refuse_sqlite_on_network_fs("sqlite:////home/user/local/e.db", mounts=MOUNTS)   # local disk: fine
    slurm.refuse_sqlite_on_network_fs("postgresql+psycopg://u@h/db", fstype="nfs")        # not SQLite: fine
    slurm.refuse_sqlite_on_network_fs("sqlite:///:memory:", fstype="nfs")


def test_bad_slurm_block_is_a_configuration_error(tmp_path):
    cfg = experiment(tmp_path, slurm_block={"gpu": 2})
    done = run_cli("--config", str(cfg), "--results", str(tmp_path / "r"), "--executor", "slurm", "rank", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert "key executor.slurm.gpu: unknown key 'gpu'" in done.stderr and "Traceback" not in done.stderr


# ------------------------------------------------------------------------------------------------ real Slurm

def test_rank_through_slurm_reattaches_after_kill_and_equals_local(tmp_path, slurm_cluster):
    """Every node a real Slurm job; the orchestrator SIGKILLed while the pretrain job runs and started again
    re-attaches (one job per node in sacct); the results equal the local executor's (same seeds)."""
    since = time.time()
    # a lease the pretrain job outlives: the second orchestrator takes the node over once it has run out
    cfg = experiment(tmp_path, pre_iters=120, lease=6.0)
    local = run_cli("--config", str(cfg), "--results", str(tmp_path / "local"), "rank", "--quiet", "--json",
                    cwd=tmp_path)
    assert local.returncode == 0, local.stderr

    args = ("--config", str(cfg), "--results", str(tmp_path / "slurm"), "--executor", "slurm", "rank", "--json")
    with open(tmp_path / "first.err", "w") as err:
        first = orchestrate(*args, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err)
    try:
        job_id = running_job(tmp_path / "slurm" / "runs" / pretrain_key(cfg))
    finally:
        first.kill()
        first.wait()
    assert slurm.sacct_state(job_id) in ("RUNNING", "COMPLETING", "COMPLETED")   # the job outlived its orchestrator
    second = run_cli(*args, cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    # the restarted orchestrator takes the node over once the killed one's lease has run out: it re-attaches to
    # the running job, or (on a fast machine the job may finish within the lease) collects its result; it never
    # submits the pretrain again
    assert "attach  pretrain:SF" in second.stderr or "done    pretrain:SF" in second.stderr, second.stderr
    assert "start   pretrain:SF" not in second.stderr, second.stderr

    store = store_of(tmp_path / "slurm")
    nodes = store.nodes()
    assert len(nodes) == 4 and all(n.state == "done" for n in nodes)
    stored = {n.job_id for n in nodes}

    def accounted():  # slurmdbd records a job's end a moment after the job has written its result
        js = slurm_jobs(tmp_path, since)
        done = {j["id"] for j in js if j["state"] == "COMPLETED"}
        return js if stored <= done else None
    jobs = wait_until(accounted, 30, "accounting to record every stored job as COMPLETED")
    by_name: dict[str, list] = {}
    for j in jobs:
        by_name.setdefault(j["name"], []).append(j)
    for n in nodes:   # exactly one sbatch per node, and it is the job stored on the node
        name = f"sa-{n.kind}-{n.key[:8]}"
        assert [j["id"] for j in by_name.get(name, [])] == [n.job_id], (name, jobs)
        assert by_name[name][0]["state"] == "COMPLETED"
        assert slurm.read_job_id(run_folder(n.run_dir, tmp_path / "slurm", n.key)) == n.job_id
        task0 = json.loads((run_folder(n.run_dir, tmp_path / "slurm", n.key) / "slurm_task_0.json").read_text())
        assert task0["SLURM_JOB_ID"] == n.job_id and task0["ORCHESTRATOR_THREADS"] == "1"
    pre = node_of(store, "pretrain")
    attempts = (run_folder(pre.run_dir, tmp_path / "slurm", pre.key) / "attempts.jsonl").read_text().splitlines()
    assert len(attempts) == 1   # re-attached, not started again

    reference = store_of(tmp_path / "local")
    mine = {e.node_key: e.metrics for e in store.evaluations()}
    theirs = {e.node_key: e.metrics for e in reference.evaluations()}
    assert set(mine) == set(theirs) and len(mine) == 2
    for key, metrics in theirs.items():
        assert mine[key] == pytest.approx(metrics, rel=1e-6, abs=1e-9)
    for kind in ("pretrain", "finetune"):
        assert node_of(store, kind).result["outputs"]["final_loss"] == pytest.approx(
            node_of(reference, kind).result["outputs"]["final_loss"], rel=1e-6)
    assert json.loads(second.stdout)["entries"] == json.loads(local.stdout)["entries"]


def test_scancel_of_a_training_requeues_it_and_it_resumes_from_its_checkpoint(tmp_path, slurm_cluster):
    cfg = experiment(tmp_path, pre_iters=1500)   # long enough to outlive KillWait (5 s) after scancel
    run_dir = tmp_path / "results" / "runs" / pretrain_key(cfg)
    cancelled: list[str] = []

    def preempt():
        def ready():
            jid = slurm.read_job_id(run_dir)
            log = run_dir / "log.jsonl"
            if jid and (run_dir / "last.pt").exists() and log.exists() and len(log.read_text().splitlines()) >= 25:
                return jid
            return None
        try:
            jid = wait_until(ready, 150, "a checkpoint of the running training")
        except AssertionError:
            return
        subprocess.run(["scancel", jid], check=True)
        cancelled.append(jid)

    watcher = threading.Thread(target=preempt, daemon=True)
    watcher.start()
    report, store = run_pretrain_only(cfg, tmp_path / "results")
    watcher.join(5)
    assert cancelled, "the training ended before it could be cancelled"
    assert report.exit_code == 0, report.failed
    node = store.node(pretrain_key(cfg))
    assert node.state == "done" and node.result["outputs"]["iters"] == 1500
    assert slurm.sacct_state(cancelled[0]) == "CANCELLED"
    new_id = slurm.read_job_id(run_dir)
    assert new_id != cancelled[0] and slurm.sacct_state(new_id) == "COMPLETED"
    assert node.job_id == new_id   # the store follows the resubmitted job, not the cancelled one

    starts = [json.loads(line) for line in (run_dir / "attempts.jsonl").read_text().splitlines()]
    assert len(starts) == 2 and starts[0]["checkpoints"] == [] and "last.pt" in starts[1]["checkpoints"]
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log] == list(range(1, 1501))   # every iteration once: nothing trained twice
    resumed_at = min(i for i, r in enumerate(log) if r["time"] > starts[1]["time"])
    assert resumed_at >= 10   # the first iterations were trained by the cancelled job, kept from its checkpoint
    assert "submitting again (1/3)" in (run_dir / "job.log").read_text()


def test_a_preempted_training_is_requeued_by_slurm_and_resumes(tmp_path, slurm_cluster):
    """Real preemption: a job in the high-priority `urgent` partition takes every CPU; Slurm signals the training
    (submitit checkpoints it: `NodeRunner.checkpoint`) and requeues it under the same job id; it resumes from
    its last checkpoint."""
    cfg = experiment(tmp_path, pre_iters=1500)   # outlives the preemption's grace time on a quiet machine
    run_dir = tmp_path / "results" / "runs" / pretrain_key(cfg)
    preemptor: list[str] = []

    def preempt():
        try:
            wait_until(lambda: (run_dir / "last.pt").exists() and slurm.read_job_id(run_dir), 150, "a checkpoint")
        except AssertionError:
            return
        cpus = subprocess.run(["sinfo", "-h", "-o", "%c"], capture_output=True, text=True).stdout.split()[0]
        out = subprocess.run(["sbatch", "--parsable", "-p", "urgent", f"--cpus-per-task={cpus}", "-o", "/dev/null",
                              "--wrap", "sleep 1"], capture_output=True, text=True, check=True).stdout
        preemptor.append(out.strip().split(";")[0])

    watcher = threading.Thread(target=preempt, daemon=True)
    watcher.start()
    report, store = run_pretrain_only(cfg, tmp_path / "results")
    watcher.join(5)
    assert preemptor, "the training ended before it could be preempted"
    assert report.exit_code == 0, report.failed
    node = store.node(pretrain_key(cfg))
    assert node.state == "done" and node.result["outputs"]["iters"] == 1500
    assert slurm.read_job_id(run_dir) == node.job_id      # requeued by Slurm: the same job, not a new one
    starts = [json.loads(line) for line in (run_dir / "attempts.jsonl").read_text().splitlines()]
    assert len(starts) == 2 and "last.pt" in starts[1]["checkpoints"]
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log] == list(range(1, 1501))
    assert all(r["time"] < starts[1]["time"] for r in log[:10])   # trained before the preemption, kept
    out = subprocess.run(["sacct", "-n", "-D", "-X", "-P", "-j", node.job_id, "-o", "State"], capture_output=True,
                         text=True).stdout.split()
    assert "PREEMPTED" in out or "REQUEUED" in out, out     # Slurm's record of the preemption


def test_a_failing_job_is_stored_as_failed_with_its_slurm_log(tmp_path, slurm_cluster):
    cfg = experiment(tmp_path)
    image = tmp_path / "data" / "pre" / "0_l.png"   # broken with its size kept: the job cannot read it
    image.write_bytes(b"\0" * image.stat().st_size)
    key = pretrain_key(cfg)                          # (its new modification time gives the node a new key)
    report, store = run_pretrain_only(cfg, tmp_path / "results")
    assert report.exit_code == 1 and key in report.failed
    node = store.node(key)
    assert node.state == "failed"
    assert "0_l.png" in node.error                                  # what failed, from the job's result
    assert f"last lines of the Slurm log of job {node.job_id}" in node.error
    log_part = node.error.split("last lines of the Slurm log", 1)[1]
    assert f"{node.job_id}_0_log.err" in log_part and "0_l.png" in log_part   # the job's own stderr
    assert slurm.sacct_state(node.job_id) == "COMPLETED"            # Slurm ran it; the node itself failed


def test_a_job_sbatch_refuses_fails_its_node_with_slurms_words(tmp_path, slurm_cluster):
    cfg = experiment(tmp_path, slurm_block={"partition": "no-such-partition"})
    report, store = run_pretrain_only(cfg, tmp_path / "results")
    assert report.exit_code == 1
    node = store.node(pretrain_key(cfg))
    assert node.state == "failed" and "sbatch refused pretrain:SF" in node.error
    assert "invalid partition" in node.error.lower()


def test_a_job_still_queued_for_its_run_folder_is_adopted_not_submitted_again(tmp_path, slurm_cluster):
    """An orchestrator killed between sbatch and recording the job id: the next submit finds the job through
    the run folder and adopts it."""
    from orchestrator.config import load_config
    from orchestrator.planning.plan import Planner
    since = time.time()
    cfg = experiment(tmp_path, pre_iters=5000)
    node = Planner(load_config(cfg)).pretrain()
    task = slurm.Task(key=node.key, kind=node.kind, name=node.name, spec=dict(node.spec, inputs={}),
                      run_dir=tmp_path / "runs" / node.key, gpus=0)
    options = {"cpus_per_task": 1, "poll_s": 0.5}
    first = slurm.SlurmExecutor(tmp_path / "slurm", options).submit(task)
    try:
        second = slurm.SlurmExecutor(tmp_path / "slurm", options).submit(task)
        assert second.job_id == first.job_id
        recorded = wait_until(lambda: slurm_jobs(None, since, f"sa-pretrain-{node.key[:8]}"), 60,
                              "the job in sacct")   # accounting records a job a moment after sbatch
        assert [j["id"] for j in recorded] == [first.job_id]
    finally:
        first.cancel()
    assert wait_until(lambda: slurm.sacct_state(first.job_id).startswith("CANCELLED"), 30, "CANCELLED")


def test_orchestrate_cancel_stops_jobs_and_the_orchestrator(tmp_path, slurm_cluster):
    since = time.time()
    cfg = experiment(tmp_path, pre_iters=5000)
    results = tmp_path / "results"
    with open(tmp_path / "orch.err", "w") as err:
        orch = orchestrate("--config", str(cfg), "--results", str(results), "--executor", "slurm", "rank",
                           cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err)
    try:
        job_id = running_job(results / "runs" / pretrain_key(cfg))
        status = run_cli("--config", str(cfg), "--results", str(results), "status", "--json", cwd=tmp_path)
        row = next(r for r in json.loads(status.stdout)["nodes"] if r["kind"] == "pretrain")
        assert (row["state"], row["slurm"]) == ("running", {"job_id": job_id, "state": "RUNNING"})
        done = run_cli("--config", str(cfg), "--results", str(results), "cancel", "--json", cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        out = json.loads(done.stdout)
        assert [(c["name"], c["job_id"]) for c in out["cancelled"]] == [("pretrain:SF", job_id)]
        assert orch.wait(60) == 130   # stopped as on Ctrl-C, not resubmitting
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait()
    assert wait_until(lambda: slurm.sacct_state(job_id).startswith("CANCELLED"), 30, "CANCELLED in sacct")
    assert [j["id"] for j in slurm_jobs(tmp_path, since)] == [job_id]   # nothing submitted again
    node = store_of(results).node(pretrain_key(cfg))
    assert node.state == "interrupted"


def test_ctrl_c_cancels_the_submitted_jobs(tmp_path, slurm_cluster):
    cfg = experiment(tmp_path, pre_iters=5000)
    results = tmp_path / "results"
    with open(tmp_path / "orch.err", "w") as err:
        orch = orchestrate("--config", str(cfg), "--results", str(results), "--executor", "slurm", "rank",
                           cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err)
    try:
        job_id = running_job(results / "runs" / pretrain_key(cfg))
        orch.send_signal(signal.SIGINT)
        assert orch.wait(60) == 130
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait()
    assert wait_until(lambda: slurm.sacct_state(job_id).startswith("CANCELLED"), 30, "CANCELLED in sacct")
    assert store_of(results).node(pretrain_key(cfg)).state == "interrupted"


def test_ddp_training_gets_one_task_per_gpu_with_ranks(tmp_path, slurm_cluster):
    """Two fake GPUs: Slurm starts two tasks, each with RANK/WORLD_SIZE and the job's CUDA_VISIBLE_DEVICES; the
    training runs as DDP over gloo (no real GPU here) and ends with one checkpoint. The block's partition,
    extra #SBATCH lines and setup lines reach the job script."""
    cfg = experiment(tmp_path, pre_iters=4, slurm_block={"gpus": 2, "cpus_per_gpu": 1, "partition": "debug",
                                                         "sbatch": ["--comment=stereo-ddp-test"],
                                                         "setup": ["export STEREO_SETUP_RAN=yes"]},
                     extra={"schedule.pretrain.batch_size": 2})
    report, store = run_pretrain_only(cfg, tmp_path / "results")
    assert report.exit_code == 0, report.failed
    node = store.node(pretrain_key(cfg))
    run_dir = run_folder(node.run_dir, tmp_path / "results", node.key)
    tasks = [json.loads((run_dir / f"slurm_task_{r}.json").read_text()) for r in (0, 1)]
    assert [(t["RANK"], t["WORLD_SIZE"], t["LOCAL_RANK"]) for t in tasks] == [("0", "2", "0"), ("1", "2", "1")]
    assert all(t["SLURM_JOB_ID"] == node.job_id and t["MASTER_ADDR"] for t in tasks)
    assert all(sorted(t["CUDA_VISIBLE_DEVICES"].split(",")) == ["0", "1"] for t in tasks)
    assert (run_dir / "final.pt").is_file() and node.result["outputs"]["iters"] == 4
    script = (Path(tmp_path / "results" / "slurm" / node.job_id) / f"{node.job_id}_submission.sh").read_text()
    for line in ("#SBATCH --partition=debug", "#SBATCH --gpus-per-node=2", "#SBATCH --ntasks-per-node=2",
                 "#SBATCH --comment=stereo-ddp-test", "export STEREO_SETUP_RAN=yes"):
        assert line in script


@pytest.mark.slow
def test_rank_on_a_budget_through_slurm_equals_local_and_continues_later(tmp_path, slurm_cluster):
    """`rank --budget halving` with every segment, evaluation and continuation a real Slurm job: the same rungs,
    stopped dataset and ranking as the local executor's; `rank --budget full` then continues the stopped run
    from its pause (only its remaining iterations) to the local run's final weights."""
    import torch
    extra = {"executor.slurm": {"cpus_per_task": 1, "poll_s": 0.5, "time": 30}, "evaluation": {"at": [0.5, 1.0]}}
    cfg = tiny_experiment(tmp_path, train=("alpha", "beta"), iters=4, extra=extra, lease=30.0)
    import yaml
    data = yaml.safe_load(cfg.read_text())
    for b in data["benchmarks"]:
        b["metric"] = "epe"   # the end-point error moves with every iteration
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    halving = ("rank", "--budget", "halving", "--keep", "1", "--eta", "100", "--quiet", "--json")
    local = run_cli("--config", str(cfg), "--results", str(tmp_path / "local"), *halving, cwd=tmp_path)
    assert local.returncode == 0, local.stderr
    remote = run_cli("--config", str(cfg), "--results", str(tmp_path / "slurm"), "--executor", "slurm", *halving,
                     cwd=tmp_path)
    assert remote.returncode == 0, remote.stderr
    mine, theirs = json.loads(remote.stdout), json.loads(local.stdout)
    assert mine["rungs"] == theirs["rungs"] and len(mine["rungs"][0]["stopped"]) == 1
    assert [(e["dataset"], e["fraction_reached"]) for e in mine["entries"]] == \
        [(e["dataset"], e["fraction_reached"]) for e in theirs["entries"]]
    assert [e["mean"] for e in mine["entries"]] == pytest.approx([e["mean"] for e in theirs["entries"]], rel=1e-6)
    assert mine["budget"] == theirs["budget"] == {"strategy": "halving", "iterations_spent": 6,
                                                  "iterations_full": 8, "fraction": 0.75}
    store = store_of(tmp_path / "slurm")
    nodes = [n for n in store.nodes() if n.state == "done"]
    assert {n.kind for n in nodes} == {"pretrain", "segment", "finetune", "evaluate"}
    assert all(n.job_id and slurm.read_job_id(run_folder(n.run_dir, tmp_path / "slurm", n.key)) == n.job_id
               for n in nodes)   # each a Slurm job
    # the survivor's two links ran in one Slurm job (one queue wait), one process: its pid in both attempts
    survivor = next(e["dataset"] for e in mine["entries"] if e["fraction_reached"] == 1.0)
    links = sorted((n for n in nodes if n.kind in ("segment", "finetune") and
                    n.name.split("@")[0].endswith(":" + survivor[:3].upper())), key=lambda n: n.kind != "segment")
    assert [n.kind for n in links] == ["segment", "finetune"]
    assert links[0].job_id == links[1].job_id
    pids = [json.loads(line)["pid"] for n in links for line in
            (run_folder(n.run_dir, tmp_path / "slurm", n.key) / "attempts.jsonl").read_text().splitlines()]
    assert len(pids) == 2 and pids[0] == pids[1]

    full = run_cli("--config", str(cfg), "--results", str(tmp_path / "slurm"), "--executor", "slurm", "rank",
                   "--quiet", "--json", cwd=tmp_path)
    assert full.returncode == 0, full.stderr
    stopped = mine["rungs"][0]["stopped"][0]
    node = next(n for n in store_of(tmp_path / "slurm").nodes() if n.kind == "finetune" and n.name.endswith(
        ":" + stopped[:3].upper()))
    log = [json.loads(line) for line in (run_folder(node.run_dir, tmp_path / "slurm", node.key) / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log] == [3, 4]                       # only the remaining iterations
    assert run_cli("--config", str(cfg), "--results", str(tmp_path / "local"), "rank", "--quiet",
                   cwd=tmp_path).returncode == 0
    a = torch.load(run_folder(node.run_dir, tmp_path / "slurm", node.key) / "final.pt", weights_only=True)["model_state"]
    b = torch.load(tmp_path / "local" / "runs" / node.key / "final.pt", weights_only=True)["model_state"]
    assert all(torch.allclose(a[k].float(), b[k].float(), rtol=1e-5, atol=1e-6) for k in a)
