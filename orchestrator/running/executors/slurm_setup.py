"""What a Slurm run is configured with, checked before anything is submitted: the `executor.slurm` options
(`check_options`, also what the configuration validates the block with) and the store's file system (SQLite on
a network file system is refused)."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

from stereo.errors import StereoError

#: Keys of the `executor.slurm` block, with what they mean (for validation and --help).
SLURM_OPTIONS = {
    "partition": "partition for trainings",
    "eval_partition": "partition for evaluations and other single-GPU nodes (default: partition)",
    "account": "account to charge",
    "qos": "quality of service",
    "gpus": "GPUs per node of a training job (DDP, one task per GPU); evaluations take eval_gpus",
    "eval_gpus": "GPUs per evaluation job (default 1 when gpus > 0, else 0)",
    "nodes": "nodes per training job",
    "cpus_per_gpu": "CPUs per GPU (per task; default 4)",
    "cpus_per_task": "CPUs per task when the job has no GPU (default 1)",
    "mem": "memory per node, e.g. 64G",
    "time": "time limit per training job in minutes (or D-HH:MM:SS; default 24 h)",
    "eval_time": "time limit of evaluation jobs (default: time, else 4 h)",
    "constraint": "node features, e.g. a100",
    "sbatch": "extra #SBATCH lines, e.g. ['--exclusive', '--mail-type=FAIL']",
    "setup": "shell lines run before the job (module load ..., source venv/bin/activate)",
    "folder": "where submitit keeps job scripts and Slurm logs (default RESULTS/slurm)",
    "max_requeue": "how often a preempted, timed-out or cancelled job is submitted again (default 3)",
    "signal_delay_s": "seconds before the time limit at which Slurm signals the job to checkpoint (default 120)",
    "max_jobs": "most jobs this orchestrator keeps submitted at once (default 256)",
    "poll_s": "seconds between two queries of squeue/sacct (default 2; one query covers every job)",
}


def _minutes(value, key: str) -> int:
    """A Slurm time limit as minutes: an int, or 'MM', 'HH:MM:SS', 'D-HH:MM:SS'."""
    if isinstance(value, bool):
        raise StereoError(f"executor.slurm.{key}: {value!r} is not a time limit (minutes or D-HH:MM:SS)")
    if isinstance(value, (int, float)) and value > 0:
        return max(1, int(round(value)))
    text = str(value).strip()
    if text.isdigit() and int(text) > 0:
        return int(text)
    m = re.fullmatch(r"(?:(\d+)-)?(?:(\d+):)?(\d+):(\d+)", text)
    if m:
        days, hours, mins, secs = (int(g) if g else 0 for g in m.groups())
        total = days * 1440 + hours * 60 + mins + (1 if secs else 0)
        if total > 0:
            return total
    raise StereoError(f"executor.slurm.{key}: {value!r} is not a time limit (minutes or D-HH:MM:SS)")


def check_options(options: Mapping[str, Any]) -> dict:
    """Validate the `executor.slurm` block: unknown keys and wrong types are configuration errors."""
    if not isinstance(options, Mapping):
        raise StereoError(f"executor.slurm: must be a mapping, got {options!r}")
    unknown = sorted(set(options) - set(SLURM_OPTIONS))
    if unknown:
        raise StereoError(f"executor.slurm: unknown key(s) {', '.join(unknown)}; known: {', '.join(SLURM_OPTIONS)}")
    out = dict(options)
    for key in ("gpus", "eval_gpus", "nodes", "cpus_per_gpu", "cpus_per_task", "max_requeue", "signal_delay_s",
                "max_jobs"):
        if key in out and (isinstance(out[key], bool) or not isinstance(out[key], int) or out[key] < 0):
            raise StereoError(f"executor.slurm.{key}: must be a non-negative integer, got {out[key]!r}")
    for key in ("nodes", "max_jobs", "cpus_per_gpu", "cpus_per_task"):
        if out.get(key) == 0:
            raise StereoError(f"executor.slurm.{key}: must be at least 1")
    for key in ("partition", "eval_partition", "account", "qos", "constraint", "folder"):
        if key in out and not isinstance(out[key], str):
            raise StereoError(f"executor.slurm.{key}: must be a string, got {out[key]!r}")
    if "mem" in out and not isinstance(out["mem"], (str, int)):
        raise StereoError(f"executor.slurm.mem: must be like 64G, got {out['mem']!r}")
    if "poll_s" in out and (isinstance(out["poll_s"], bool) or not isinstance(out["poll_s"], (int, float))
                            or out["poll_s"] <= 0):
        raise StereoError(f"executor.slurm.poll_s: must be a positive number, got {out['poll_s']!r}")
    for key in ("sbatch", "setup"):
        if key in out:
            if isinstance(out[key], str):
                out[key] = [out[key]]
            if not isinstance(out[key], list) or not all(isinstance(x, str) for x in out[key]):
                raise StereoError(f"executor.slurm.{key}: must be a list of strings")
    if "sbatch" in out:
        _sbatch_pairs(out["sbatch"])
    for key in ("time", "eval_time"):
        if key in out:
            out[key] = _minutes(out[key], key)
    return out


def _sbatch_pairs(lines: list[str]) -> dict:
    """['--exclusive', '--mail-type=FAIL', '#SBATCH --foo=1'] → submitit's additional parameters."""
    extra = {}
    for line in lines:
        text = line.strip()
        text = text[len("#SBATCH"):].strip() if text.startswith("#SBATCH") else text
        text = text.lstrip("-")
        key, sep, value = text.partition("=")
        if not sep and " " in key:  # '--mail-type FAIL'
            key, _, value = key.partition(" ")
        key, value = key.strip(), value.strip()
        if not key or " " in key:
            raise StereoError(f"executor.slurm.sbatch: cannot read {line!r} (write it as --name=value)")
        extra[key.replace("-", "_")] = value
    return extra


NETWORK_FS = {"nfs", "nfs4", "cifs", "smbfs", "smb3", "lustre", "gpfs", "beegfs", "glusterfs", "fuse.glusterfs",
              "ceph", "fuse.ceph", "9p", "afs", "fuse.sshfs", "panfs", "wekafs", "fuse.beegfs", "orangefs"}


def _read_mounts() -> str:
    try:
        return Path("/proc/mounts").read_text()
    except OSError:
        return ""


def filesystem_type(path: Path, mounts: str | None = None) -> str:
    """The type of the file system holding `path`: the longest mount point of /proc/mounts (or the `mounts`
    text given) that contains it; empty when unknown."""
    path = Path(path).resolve()
    best, fstype = "", ""
    for line in (_read_mounts() if mounts is None else mounts).splitlines():
        parts = line.split()
        if len(parts) < 3:
            continue
        mount = parts[1].replace("\\040", " ")
        inside = str(path) == mount or mount == "/" or str(path).startswith(mount.rstrip("/") + "/")
        if inside and len(mount) >= len(best):
            best, fstype = mount, parts[2]
    return fstype


def sqlite_path(store_url: str) -> Path | None:
    """The database file of a sqlite URL (None for other databases and in-memory SQLite)."""
    if not store_url.startswith("sqlite"):
        return None
    path = store_url.split(":///", 1)[-1] if ":///" in store_url else ""
    path = path.split("?", 1)[0]
    if not path or path == ":memory:":
        return None
    return Path(path)


def refuse_sqlite_on_network_fs(store_url: str, fstype: str | None = None, mounts: str | None = None) -> None:
    """SQLite on a network file system corrupts or locks under many writers: refuse it with the Slurm executor.
    `fstype` or `mounts` replace what /proc/mounts says (tests, other systems)."""
    path = sqlite_path(store_url)
    if path is None:
        return
    if fstype is None:
        where = path.parent
        while mounts is None and not where.exists() and where != where.parent:  # the folder may not exist yet
            where = where.parent
        fstype = filesystem_type(where, mounts)
    if fstype in NETWORK_FS:
        raise StereoError(f"the store {path} is SQLite on a network file system ({fstype}); with the slurm executor "
                          f"use PostgreSQL: --store postgresql+psycopg://USER:PASSWORD@HOST/DB")
