"""What a job runs: `python -m orchestrator.running.jobs RUN_DIR` (local subprocess or Slurm) → `run_node(spec,
run_dir)`.

A job reads `RUN_DIR/task.json`, calls the `stereo` library (or an external trainer), writes only into RUN_DIR
and ends with `RUN_DIR/result.json` (atomically). It never touches the store: compute nodes need no database.
Trainings resume from the last checkpoint in RUN_DIR; a lock on RUN_DIR keeps two processes from ever
training into the same folder at once. Each attempt is logged in `RUN_DIR/attempts.jsonl` with the
checkpoints it found, which shows whether a run resumed or started from scratch.

A segment's job goes on into the next link in the same process when the executor hands it over (`_Chain`;
the protocol is in `executors.base`): it writes the segment's result.json, parks, and on a handoff takes the
next folder's lock, records its attempt there (same pid) and trains on from memory (`stereo.train`'s `pause`),
exactly as a fresh job resuming that folder would.
"""
from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import shutil
import signal
import socket
import sys
import time
import traceback
from pathlib import Path
from typing import Callable

from orchestrator.running.executors.base import (HANDOFF_FILE, HOLD_ENV, JOB_LOG, PARKED_FILE, RESULT_FILE, TAKEN_FILE,
                                                 TASK_FILE, continues, read_json, write_json_atomic)
from orchestrator.running.external import run_external_predictions, run_external_training
from stereo import pseudo
from stereo.datasets import build_dataset
from stereo.datasets.base import file_sha256
from stereo.datasets.mixing import concat
from stereo.errors import StereoError, TrainingError
from stereo.tracking import log_evaluation

HANDLERS: dict[str, Callable[[dict, Path], dict]] = {}
ATTEMPTS_FILE = "attempts.jsonl"
PARTIAL_PRETRAIN = "pretrain_partial.pt"      # pretrain: {strict: false}: the loaded model, in its run folder


def handles(*kinds: str):
    """Register the function that runs nodes of `kinds` (a new node kind is one more handler)."""
    def wrap(fn):
        for kind in kinds:
            HANDLERS[kind] = fn
        return fn
    return wrap


def run_node(spec: dict, run_dir, pause=None) -> dict:
    """Run one node described by `spec` (its dependencies' outputs under spec["inputs"]); returns its outputs.
    `pause` (a segment only; `_Chain.pause`): called with a paused segment's outputs, it returns the next link's
    (run folder, spec) to go on with in process, or None."""
    run_dir = Path(run_dir)
    try:
        handler = HANDLERS[spec["kind"]]
    except KeyError:
        raise StereoError(f"unknown node kind {spec.get('kind')!r}; known: {', '.join(sorted(HANDLERS))}") from None
    return handler(spec, run_dir, pause=pause) if pause is not None else handler(spec, run_dir)


def _input(spec: dict, key: str | None) -> dict:
    if key is None:
        return {}
    try:
        return spec["inputs"][key]
    except KeyError:
        raise StereoError(f"node input {key} is missing from the task (its node is not done)") from None


def build_dataset_from_spec(ds: dict, spec: dict | None = None):
    """A `StereoDataset` from a dataset spec (a synthesised source reads its synth node's output folder)."""
    options = dict(ds.get("options") or {})
    if options.get("split"):
        options["split"] = Path(options["split"])
    root = ds["root"]
    synth_key = ((spec or {}).get("synth") or {}).get(ds["name"])
    if synth_key:
        root = _input(spec, synth_key)["root"]
    return build_dataset(ds["format"], root, name=ds["name"], **options)


def _training_dataset(spec: dict):
    datasets = [build_dataset_from_spec(d, spec) for d in spec["datasets"]]
    if len(datasets) == 1:
        return datasets[0]
    return concat(datasets)


def _model_name(model: dict) -> str:
    return model.get("target") or model["name"]


def _trainable(model: dict) -> bool:
    if model.get("train_command"):
        return True
    from stereo.models import create_model
    m = create_model(_model_name(model), **(model.get("args") or {}))
    return bool(getattr(m, "trainable", True)) and any(p.requires_grad for p in m.parameters())


def _torch_threads() -> None:
    threads = os.environ.get("ORCHESTRATOR_THREADS")
    if threads:
        import torch
        torch.set_num_threads(int(threads))


def continue_from(checkpoint: str, run_dir: Path) -> None:
    """Start this run folder from an earlier segment's checkpoint (orchestrator.planning.segments): linked in as
    `last.pt` unless the folder already holds a checkpoint as far or further on. Checkpoints are replaced by
    rename, never rewritten in place, so a hard link never changes the segment's own file."""
    import torch
    from stereo.train import FINAL, LAST
    src = Path(checkpoint)

    def iteration(path: Path) -> int:
        return int(torch.load(path, map_location="cpu", weights_only=True).get("iteration", 0))

    own = [run_dir / name for name in (FINAL, LAST) if (run_dir / name).is_file()]
    if own and iteration(own[0]) >= iteration(src):
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / f".{LAST}.continue"
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:  # another file system, or no hard links there
        shutil.copyfile(src, tmp)
    os.replace(tmp, run_dir / LAST)


def partial_pretrain(spec: dict, ckpt: Path, run_dir: Path) -> Path:
    """`pretrain: {strict: false}`: the configured model with what fits of `ckpt` (by name and shape; the missing
    and unexpected keys are printed), the rest initialised under the node's seed, saved in the run folder: the
    fine-tunes and the baseline's evaluations then load it strictly."""
    import torch
    from stereo.models import load_model, save_checkpoint
    model = spec["model"]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(spec.get("seed", 0)))
        net = load_model(ckpt, model_name=_model_name(model), model_args=dict(model.get("args") or {}), strict=False)
    out = Path(run_dir) / PARTIAL_PRETRAIN
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, net, provenance={"source": str(ckpt.resolve()), "sha256": file_sha256(ckpt),
                                          "layout": net.checkpoint_layout, "partial": True})
    return out


@handles("pretrain", "finetune", "mix", "segment")
def train_node(spec: dict, run_dir: Path, pause=None) -> dict:
    """Train (or resume) a model; a classical model without parameters is passed through untrained. A segment
    (`stop_at`) continues the previous segment's checkpoint (`resume`) and pauses at its iteration."""
    model = spec["model"]
    if spec.get("checkpoint"):
        ckpt = Path(spec["checkpoint"])
        if not ckpt.is_file():
            raise StereoError(f"pretrain checkpoint {ckpt} does not exist")
        if spec.get("strict", True) is False:
            return {"checkpoint": str(partial_pretrain(spec, ckpt, run_dir)), "iters": 0, "partial": True}
        return {"checkpoint": str(ckpt), "iters": 0}
    init = _input(spec, spec.get("init")).get("checkpoint") if spec.get("init") else None
    if not _trainable(model):
        return {"checkpoint": None, "untrained": True, "iters": 0}
    dataset = _training_dataset(spec)
    schedule = dict(spec["schedule"])
    if model.get("train_command"):
        checkpoint = run_external_training(model, dataset, Path(init) if init else None, int(schedule["iters"]),
                                           run_dir, seed=int(spec.get("seed", 0)))
        return {"checkpoint": str(checkpoint), "iters": int(schedule["iters"]), "external": True}
    from stereo.train import train
    config = _train_config(spec, run_dir, init)
    _torch_threads()
    if spec.get("resume"):
        continue_from(_input(spec, spec["resume"])["checkpoint"], run_dir)
    on_pause = None
    if pause is not None:
        def on_pause(paused):
            follow = pause(_train_outputs(paused))
            if follow is None:
                return None
            next_dir, next_spec = follow
            continue_from(_input(next_spec, next_spec["resume"])["checkpoint"], next_dir)
            return next_dir, _train_config(next_spec, next_dir, init)
    return _train_outputs(train(config, dataset, run_dir, pause=on_pause))


def _train_outputs(result) -> dict:
    return {"checkpoint": str(result.checkpoint), "iters": int(result.iters), "final_loss": float(result.final_loss),
            "train_seconds": float(result.seconds)}


def _train_config(spec: dict, run_dir: Path, init: str | None):
    """The `stereo.train.TrainConfig` of a training node (a segment pauses at its `stop_at`)."""
    from stereo.train import TrainConfig
    model, schedule = spec["model"], dict(spec["schedule"])
    allowed = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(schedule) - allowed)
    if unknown:
        raise TrainingError(f"schedule keys {unknown} are not training options; known: {', '.join(sorted(allowed))}")
    schedule["stop_at"] = spec.get("stop_at")
    tracking = spec.get("tracking") or {}
    if tracking.get("tensorboard") is not None:
        schedule["tensorboard"] = tracking["tensorboard"]
    if tracking.get("mlflow"):
        schedule["mlflow"] = {**tracking["mlflow"], "key": Path(run_dir).name,
                              "params": {"datasets": [d.get("name") for d in spec["datasets"]]}}
    return TrainConfig(model=_model_name(model), model_args=dict(model.get("args") or {}), init=init,
                       seed=int(spec.get("seed", 0)), **schedule)


@handles("evaluate")
def evaluate_node(spec: dict, run_dir: Path) -> dict:
    """Score the model node's checkpoint zero-shot on one benchmark under the configured protocol."""
    from stereo.evaluate import PredictionFolder, evaluate
    model_spec = spec["model"]
    trained = _input(spec, spec["model_node"])
    dataset = build_dataset_from_spec(spec["dataset"], spec)
    save = run_dir / "predictions" if spec.get("save_predictions") else None
    if model_spec.get("predict_command"):
        pred_dir = run_dir / "external_predictions"
        checkpoint = trained.get("checkpoint")
        run_external_predictions(model_spec, Path(checkpoint) if checkpoint else None, dataset, pred_dir)
        predictor = PredictionFolder(pred_dir)
    else:
        _torch_threads()
        from stereo.models import create_model, load_model
        if trained.get("checkpoint"):
            # the configured model, never one named in the file (a checkpoint is data)
            predictor = load_model(trained["checkpoint"], model_name=_model_name(model_spec),
                                   model_args=dict(model_spec.get("args") or {}))
        else:
            predictor = create_model(_model_name(model_spec), **(model_spec.get("args") or {}))
        import torch
        if torch.cuda.is_available():
            predictor = predictor.cuda()
    result = evaluate(predictor, dataset, spec["benchmark"], protocol=spec["protocol"], save_predictions=save)
    out = result.to_dict()
    if spec.get("all_pixels"):  # opted in: samples without a non-occlusion mask were scored on every GT pixel
        out["protocol"] = f"{out['protocol']}+all-pixels"
        out["all_pixels"] = list(spec["all_pixels"])
    if save is not None:
        out["predictions"] = {im["name"]: str(save / f"{im['name']}.pfm") for im in out["images"]}
    mlflow = (spec.get("tracking") or {}).get("mlflow")
    if mlflow:   # the scores join the MLflow run of the model they belong to
        log_evaluation(mlflow, spec["model_node"], spec["benchmark"], out.get("mean") or {})
    return {"evaluation": out}


@handles("synth")
def synth_node(spec: dict, run_dir: Path) -> dict:
    """Write a pseudo-stereo source with `stereo.pseudo.synthesize`; its output folder is the dataset root."""
    synthesize = getattr(pseudo, "synthesize", None)
    if synthesize is None:
        raise StereoError("stereo.pseudo.synthesize is not available in this installation")
    out_dir = run_dir / "data"
    options = dict(spec["synth"])
    synthesize(out_dir=out_dir, **options)
    return {"root": str(out_dir)}


# ---------------------------------------------------------------------------------------------- process

def _die_with_parent() -> None:
    """Exit when the orchestrator that started us is gone (Linux parent-death signal)."""
    parent = os.environ.get("ORCHESTRATOR_PARENT_PID")
    if not parent or not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except OSError:
        return


def _lock(run_dir: Path):
    """An exclusive lock on the run folder, held until the process ends (waits for a dying predecessor)."""
    import fcntl  # POSIX only: the run folder's lock
    fh = open(run_dir / ".lock", "w")
    fcntl.flock(fh, fcntl.LOCK_EX)
    return fh


def _record_attempt(run_dir: Path, **extra) -> None:
    checkpoints = sorted(p.name for p in run_dir.glob("*.pt"))
    with open(run_dir / ATTEMPTS_FILE, "a") as fh:
        fh.write(json.dumps({"event": "start", "time": time.time(), "pid": os.getpid(), "host": socket.gethostname(),
                             "checkpoints": checkpoints, **extra}) + "\n")


def _finished(result: dict, started: float) -> dict:
    return dict(result, seconds=time.time() - started, host=socket.gethostname())


class _Chain:
    """The links of one training this process runs: the folder it works in now, with its task and lock. At a
    segment's pause (`pause`) it writes that folder's result, parks, and waits `hold` seconds for a handoff
    (`executors.base`); None when it stops, else the next link's (run folder, spec)."""

    def __init__(self, run_dir: Path, task: dict, lock, hold: float, poll: float = 0.05):
        self.run_dir, self.task, self.lock, self.hold, self.poll = run_dir, task, lock, hold, poll
        self.started = time.time()
        self.written = False      # this folder's result.json is written (at the pause)

    def pause(self, outputs: dict) -> tuple[Path, dict] | None:
        run_dir = self.run_dir
        write_json_atomic(run_dir / RESULT_FILE, _finished({"status": "ok", "outputs": outputs}, self.started))
        self.written = True
        if self.lock is not None:
            self.lock.close()
            self.lock = None
        _free_cached_gpu_memory()
        write_json_atomic(run_dir / PARKED_FILE, {"pid": os.getpid(), "key": self.task["key"], "time": time.time()})
        handoff = self._wait(run_dir)
        for name in (HANDOFF_FILE, TAKEN_FILE, PARKED_FILE):
            (run_dir / name).unlink(missing_ok=True)
        if not handoff or handoff.get("stop") or not handoff.get("run_dir"):
            return None
        next_dir = Path(handoff["run_dir"]).resolve()
        task = read_json(next_dir / TASK_FILE)
        if task is None or not continues(task["spec"], self.task["key"], self.task["spec"]):
            print(f"handoff to {next_dir} refused: its task does not continue {self.task['key']}", file=sys.stderr)
            return None
        self.lock = _lock(next_dir)
        self.run_dir, self.task, self.written, self.started = next_dir, task, False, time.time()
        os.chdir(next_dir)
        _log_to(next_dir / JOB_LOG)
        _record_attempt(next_dir, handoff_from=run_dir.name)
        return next_dir, task["spec"]

    def _wait(self, run_dir: Path) -> dict | None:
        """The handoff for `run_dir`, or None when `hold` seconds pass first (parked.json renamed away by us)."""
        deadline = time.monotonic() + self.hold
        while True:
            found = read_json(run_dir / HANDOFF_FILE)
            if found is not None:
                return found
            if time.monotonic() > deadline:
                try:
                    os.rename(run_dir / PARKED_FILE, run_dir / TAKEN_FILE)
                    return None                       # nobody took it: the wait is over
                except FileNotFoundError:             # an executor took it just now: its handoff is on the way
                    deadline = time.monotonic() + 30.0
            time.sleep(self.poll)


def _free_cached_gpu_memory() -> None:
    """While parked, give the GPU's cached blocks back (the model and optimizer stay)."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.empty_cache()


def _log_to(path: Path) -> None:
    """Send this process's stdout and stderr to `path` (appended): the next link's job.log."""
    sys.stdout.flush()
    sys.stderr.flush()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def _hold_seconds(task: dict) -> float:
    """How long this job waits at a segment's end for the next link: `HOLD_ENV` (the executor sets it), for a
    single-process trainable segment only (DDP ranks and external trainers end as before)."""
    if task.get("kind") != "segment" or int(os.environ.get("WORLD_SIZE", "1")) != 1:
        return 0.0
    try:
        return max(0.0, float(os.environ.get(HOLD_ENV) or 0))
    except ValueError:
        return 0.0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m orchestrator.running.jobs RUN_DIR", file=sys.stderr)
        return 2
    run_dir = Path(argv[0]).resolve()
    _die_with_parent()
    rank0 = int(os.environ.get("RANK", "0")) == 0
    # global rank 0 only: one lock per node of a multi-node job would block on the shared run folder forever
    lock = _lock(run_dir) if rank0 else None
    task = json.loads((run_dir / TASK_FILE).read_text())
    if rank0:
        _record_attempt(run_dir)
    hold = _hold_seconds(task) if rank0 else 0.0
    chain = _Chain(run_dir, task, lock, hold)
    try:
        outputs = run_node(task["spec"], run_dir, pause=chain.pause if hold > 0 else None)
        result = {"status": "ok", "outputs": outputs}
    except StereoError as exc:
        result = {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
    except Exception as exc:  # a bug or a crash in a node: stored with its traceback, the others go on
        tb = traceback.format_exc(limit=8)
        result = {"status": "error", "error": f"{type(exc).__name__}: {exc}\n{tb}"}
    result = _finished(result, chain.started)
    if rank0 and not chain.written:   # a parked segment that was not handed on has its result already
        write_json_atomic(chain.run_dir / RESULT_FILE, result)
    if result["status"] != "ok":
        print(result["error"], file=sys.stderr)
    if chain.lock is not None:
        chain.lock.close()
    return 0 if result["status"] == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
