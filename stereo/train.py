"""Iteration-based, reproducible training with the Stereo Anything recipe as defaults.

Reproducibility: the data stream is a pure function of the run seed. Stream position p (iteration · global batch
+ slot in the batch) maps to (epoch, slot) → sample index through `dataset.epoch_order(seed, epoch)`, and its
augmentation seed is derived from (seed, iteration, p). The model is initialised under a fixed seed, the
training-time torch RNG is seeded and saved, and the DataLoader gets its own generator. So the result depends
neither on the number of loader workers nor on where a run was interrupted: resuming from a checkpoint gives
bit-identical final weights on CPU (on GPU, up to cuDNN/atomics non-determinism).

Checkpoints (`last.pt` every `checkpoint_every` iterations, `final.pt` at the end; atomic writes) hold the model,
optimizer, scheduler, scaler, RNG states, the iteration (= data position / global batch) and the config.
DDP: torchrun environment (see `stereo.distributed`); every rank takes its slice of each global batch, only
rank 0 writes. The default loss averages over each rank's supervised pixels, so DDP equals single-process
training exactly when ranks have equal supervised-pixel counts (e.g. fully valid crops); otherwise it is the
usual DDP approximation.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import random
import time
import warnings
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from stereo import distributed
from stereo.errors import TrainingError
from stereo.memory import init_loader_worker, keep_freed_memory
from stereo.models import canonical_name, create_model, load_checkpoint, load_into, load_weights
from stereo.models.checkpoint import atomic_torch_save, model_state
from stereo.models.loss import sequence_loss
from stereo.superpixels import LABEL_KEY as SUPERPIXELS, AddSuperpixels
from stereo.tracking import open_trackers
from stereo.transforms import Compose, build_train_transform, collate

OCCLUDED = "occluded"   # batch key (stereo.transforms.collate): GT pixels the dataset marks occluded

LAST, FINAL, LOG = "last.pt", "final.pt", "log.jsonl"
SUPERPIXEL_CACHE = "superpixel-cache"  # default cache of LSC labels, beside the run folder


def kept_checkpoint(out_dir, iteration: int) -> Path:
    """The checkpoint `keep_at` / `stop_at` keep of iteration n: `out_dir/iter_<n>.pt` (resumable)."""
    return Path(out_dir) / f"iter_{int(iteration)}.pt"


# called at a pause with the paused segment's TrainResult: None stops, (out_dir, config) goes on in process
Pause = Callable[["TrainResult"], "tuple[Path, TrainConfig] | None"]

AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
CLIP_MODES = ("value", "norm", "none")


@dataclass
class TrainConfig:
    """One training run as plain data. Defaults: the paper's fine-tuning recipe (protocol.md), except clipping:
    by value 0.1 (SceneFlow, mixes); single-dataset fine-tunes clip by norm (`clip_mode="norm"`, docs/RECIPE.md)."""

    model: str = "corr2d-s"
    model_args: dict[str, Any] = field(default_factory=dict)
    iters: int = 31250
    batch_size: int = 16                       # global, split over DDP ranks
    crop: tuple[int, int] = (352, 640)         # H, W
    lr: float = 5e-4
    weight_decay: float = 1e-5
    eps: float = 1e-8
    pct_start: float = 0.05                    # OneCycle, cosine annealing, no momentum cycling
    clip_mode: str = "value"                   # "value" (SceneFlow, mixes) | "norm" (single-dataset) | "none"
    clip_value: float = 0.1                    # clip_mode "value": each gradient element to [-v, v]
    max_norm: float = 1.0                      # clip_mode "norm": the total gradient 2-norm
    max_disp: float = 192                      # supervision: 0 < gt < max_disp
    augment: dict[str, Any] = field(default_factory=dict)  # keyword arguments of build_train_transform
    seed: int = 0
    init: str | None = None                    # checkpoint to start from (e.g. the SceneFlow model)
    init_strict: bool = True                   # False: load what fits of `init` (another head), print the rest
    amp: str | None = None                     # None | "bf16" | "fp16" (CUDA only; fp16 uses a GradScaler)
    channels_last: bool = True                 # CUDA only, 4-D inputs
    compile: bool = False                      # torch.compile the model
    checkpoint_every: int = 1000               # 0: only the final checkpoint
    log_every: int = 50
    workers: int = 2
    tensorboard: bool | None = None            # TensorBoard scalars in out_dir/tb; None: when tensorboard is installed
    mlflow: dict | None = None                 # an MLflow run (stereo.tracking.MlflowTracker settings: uri, ...)
    device: str | None = None                  # default: cuda:LOCAL_RANK when available, else cpu
    keep_at: tuple[int, ...] = ()              # iterations whose checkpoint is kept as iter_<n>.pt
    stop_at: int | None = None                 # pause after this iteration (iter_<n>.pt); a rerun continues

    # fields that do not change the result (may differ when resuming): stopping at an iteration and continuing
    # later is the same run, with the OneCycle schedule over the full `iters`
    RUNTIME_FIELDS = ("checkpoint_every", "log_every", "workers", "tensorboard", "mlflow", "device", "compile", "keep_at",
                      "stop_at")

    def __post_init__(self):
        self.crop = tuple(int(v) for v in self.crop)
        self.keep_at = tuple(sorted({int(v) for v in self.keep_at}))
        self.model, self.model_args = canonical_name(self.model, self.model_args)

    def validate(self, world_size: int = 1) -> None:
        problems = []
        if self.iters < 1:
            problems.append(f"iters must be >= 1, got {self.iters}")
        if self.batch_size < 1 or self.batch_size % world_size:
            problems.append(f"batch_size {self.batch_size} must be a positive multiple of the world size {world_size}")
        if len(self.crop) != 2 or min(self.crop) < 1:
            problems.append(f"crop must be (height, width), got {self.crop}")
        if self.amp not in (None, *AMP_DTYPES):
            problems.append(f"amp must be None, 'bf16' or 'fp16', got {self.amp!r}")
        if self.lr <= 0 or not 0 < self.pct_start < 1:
            problems.append(f"need lr > 0 and 0 < pct_start < 1, got lr={self.lr}, pct_start={self.pct_start}")
        if self.clip_mode not in CLIP_MODES:
            problems.append(f"clip_mode must be one of {', '.join(CLIP_MODES)}, got {self.clip_mode!r}")
        if not (self.clip_value > 0 and self.max_norm > 0):
            problems.append(f"need clip_value > 0 and max_norm > 0, got {self.clip_value}, {self.max_norm}")
        if self.stop_at is not None and not 1 <= self.stop_at <= self.iters:
            problems.append(f"stop_at must be within 1..iters ({self.iters}), got {self.stop_at}")
        if any(not 1 <= n <= self.iters for n in self.keep_at):
            problems.append(f"keep_at iterations must be within 1..iters ({self.iters}), got {list(self.keep_at)}")
        if self.checkpoint_every < 0 or self.log_every < 1 or self.workers < 0:
            problems.append("checkpoint_every >= 0, log_every >= 1 and workers >= 0 are required")
        if problems:
            raise TrainingError("bad training configuration: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["crop"] = list(self.crop)
        return d

    def result_fields(self) -> dict[str, Any]:
        """The fields that decide the trained weights (compared when resuming)."""
        return {k: v for k, v in self.to_dict().items() if k not in self.RUNTIME_FIELDS}


@dataclass(frozen=True)
class TrainResult:
    checkpoint: Path
    iters: int
    final_loss: float
    seconds: float


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers (stable across processes and platforms, unlike hash())."""
    digest = hashlib.blake2b(":".join(str(int(p)) for p in parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


class StreamBatchSampler(Sampler):
    """Yields, per iteration, this rank's list of (sample index, augmentation seed) keys.

    Position p = iteration · global_batch + slot; epoch, k = divmod(p, len(dataset)); index =
    epoch_order(seed, epoch)[k]; augmentation seed = derive_seed(seed, iteration, p).
    """

    def __init__(self, dataset, seed: int, global_batch: int, start: int, stop: int, rank: int = 0, world: int = 1):
        self.dataset, self.seed, self.global_batch = dataset, seed, global_batch
        self.start, self.stop, self.rank, self.world = start, stop, rank, world
        self.local = global_batch // world
        self._orders: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.stop - self.start

    def _order(self, epoch: int) -> np.ndarray:
        if epoch not in self._orders:
            self._orders = {epoch: np.asarray(self.dataset.epoch_order(self.seed, epoch))}
        return self._orders[epoch]

    def keys(self, iteration: int) -> list[tuple[int, int]]:
        n = len(self.dataset)
        out = []
        for slot in range(self.rank * self.local, (self.rank + 1) * self.local):
            p = iteration * self.global_batch + slot
            epoch, k = divmod(p, n)
            out.append((int(self._order(epoch)[k]), derive_seed(self.seed, iteration, p)))
        return out

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for iteration in range(self.start, self.stop):
            yield self.keys(iteration)


# --- RNG state as plain data (checkpoints load with weights_only=True) ------------------------------------

def _rng_state(use_cuda: bool) -> dict[str, Any]:
    np_state = np.random.get_state(legacy=False)
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if use_cuda else [],
            "numpy": {"bit_generator": np_state["bit_generator"], "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
                      "pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                      "gauss": float(np_state["gauss"])},
            "python": random.getstate()}


def _set_rng_state(state: dict[str, Any], use_cuda: bool) -> None:
    torch.set_rng_state(state["torch"])
    if use_cuda and state.get("cuda"):
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state({"bit_generator": n["bit_generator"],
                         "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]},
                         "has_gauss": n["has_gauss"], "gauss": n["gauss"]})
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


class RandomStartWarning(UserWarning):
    """Training starts from random weights where the model's published recipe starts from pre-trained ones."""


# --- pieces of the run --------------------------------------------------------------------------------------

def _build_model(config: TrainConfig) -> torch.nn.Module:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(config.seed, 0x6D6F64656C))  # "model": init depends only on the seed
        model = create_model(config.model, **config.model_args)
    if not getattr(model, "trainable", True) or not any(p.requires_grad for p in model.parameters()):
        raise TrainingError(f"model {config.model!r} has no trainable parameters (a classical method); "
                            "evaluate it directly instead of training it")
    return model


def _training_transform(config: TrainConfig):
    try:
        return build_train_transform(crop=config.crop, **config.augment)
    except TypeError as exc:
        raise TrainingError(f"bad augmentation options {sorted(config.augment)}: {exc}") from exc


def _loss(model, output, batch, max_disp):
    if callable(getattr(model, "loss", None)):
        extra = {SUPERPIXELS: batch[SUPERPIXELS]} if getattr(model, "needs_superpixels", False) else {}
        if getattr(model, "uses_occlusion", False):
            extra[OCCLUDED] = batch.get(OCCLUDED)   # None: no sample's dataset passes occlusion
        return model.loss(output, batch["disp"], batch["valid"], **extra)
    return sequence_loss(output, batch["disp"], batch["valid"], max_disp=max_disp,
                         weights=getattr(model, "loss_weights", None))


def compute_loss(runner, bare, batch: dict, device, max_disp: float, autocast, channels_last: bool) -> torch.Tensor:
    """Forward one collated batch (under `autocast`) and return the model's own loss or the default one."""
    left, right = batch["left"].to(device, non_blocking=True), batch["right"].to(device, non_blocking=True)
    target = {k: batch[k].to(device, non_blocking=True) for k in ("disp", "valid", SUPERPIXELS, OCCLUDED)
              if k in batch}
    if channels_last:
        left = left.contiguous(memory_format=torch.channels_last)
        right = right.contiguous(memory_format=torch.channels_last)
    with autocast:
        output = runner(left, right)
    return _loss(bare, output, target, max_disp)


def clip_gradients(parameters, mode: str, clip_value: float = 0.1, max_norm: float = 1.0) -> None:
    """Clip in place: by value (every element to [-clip_value, clip_value]), by the total 2-norm, or not at all.
    The released configs clip by value for SceneFlow and mixes and by norm for single-dataset fine-tunes."""
    if mode == "value":
        torch.nn.utils.clip_grad_value_(parameters, clip_value)
    elif mode == "norm":
        torch.nn.utils.clip_grad_norm_(parameters, max_norm)
    elif mode != "none":
        raise TrainingError(f"clip_mode must be one of {', '.join(CLIP_MODES)}, got {mode!r}")


def optimizer_step(loss: torch.Tensor, model, optimizer, scaler, clip_value: float = 0.1, clip_mode: str = "value",
                   max_norm: float = 1.0) -> None:
    """Backward (scaled for fp16), clip gradients (`clip_gradients`), step; the scheduler is stepped by the caller."""
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    scaler.unscale_(optimizer)
    clip_gradients(list(model.parameters()), clip_mode, clip_value, max_norm)
    scaler.step(optimizer)
    scaler.update()


def parameter_groups(model, lr: float, weight_decay: float):
    """The optimizer's parameter groups: the model's own (`model.param_groups(lr=..., weight_decay=...)`, e.g.
    NMRF's backbone at a lower rate) when it defines them, else all parameters at the configured values."""
    make = getattr(model, "param_groups", None)
    if not callable(make):
        return [{"params": [p for p in model.parameters() if p.requires_grad]}]
    groups = list(make(lr=lr, weight_decay=weight_decay))
    seen: set[int] = set()
    for g in groups:
        if not isinstance(g, dict) or "params" not in g:
            raise TrainingError(f"{type(model).__name__}.param_groups must return dicts with 'params', got {g!r}")
        g["params"] = list(g["params"])
        ids = {id(p) for p in g["params"]}
        if ids & seen:
            raise TrainingError(f"{type(model).__name__}.param_groups names a parameter in two groups")
        seen |= ids
    missing = [n for n, p in model.named_parameters() if p.requires_grad and id(p) not in seen]
    if missing:
        raise TrainingError(f"{type(model).__name__}.param_groups leaves trainable parameters out: "
                            f"{', '.join(missing[:5])}")
    return groups


def _find_resume(out_dir: Path) -> Path | None:
    for name in (FINAL, LAST):
        if (out_dir / name).is_file():
            return out_dir / name
    return None


def _check_resumable(ckpt: dict, config: TrainConfig, path: Path) -> None:
    saved = ckpt.get("config", {})
    mine = config.result_fields()
    diff = [k for k in mine if k in saved and _plain(saved[k]) != _plain(mine[k])]
    if diff:
        shown = ", ".join(f"{k}: {saved[k]!r} in the checkpoint, {mine[k]!r} now" for k in diff)
        raise TrainingError(f"{path} was written by a different run ({shown}); use another output folder")


def _plain(v):
    return json.loads(json.dumps(v))


class JsonLog:
    """`log.jsonl` on rank 0: one JSON object per log step; on resume, lines past the checkpoint are dropped."""

    def __init__(self, path: Path, resume_iter: int, enabled: bool):
        self.path, self.enabled = path, enabled
        if not enabled:
            return
        kept = []
        if path.is_file() and resume_iter > 0:
            for line in path.read_text().splitlines():
                try:
                    if json.loads(line).get("iter", 0) <= resume_iter:
                        kept.append(line)
                except json.JSONDecodeError:
                    break  # a torn last line from a crash
        path.write_text("".join(line + "\n" for line in kept))

    def write(self, record: dict) -> None:
        if self.enabled:
            with self.path.open("a") as fh:
                fh.write(json.dumps(record) + "\n")


# --- the loop -----------------------------------------------------------------------------------------------

def train(config: TrainConfig, dataset, out_dir, progress: Callable[[int, int, float], None] | None = None,
          transform=None, superpixel_cache=None, pause: Pause | None = None) -> TrainResult:
    """Train (or resume) one model; returns the final checkpoint `out_dir/final.pt`.

    `dataset` follows the StereoDataset interface; its augmentation is set here to `transform` (default:
    `build_train_transform(crop=config.crop, **config.augment)`). `progress(done, total, loss)` is called after
    every iteration on rank 0. Rerunning with the same `out_dir` resumes from its last checkpoint (or returns
    at once when `final.pt` is complete). Models with `needs_superpixels` get LSC labels of each left image,
    cached in `superpixel_cache` (default: `out_dir/../superpixel-cache`, never the dataset root).

    `pause(result)` (single process only; `result`: the paused segment's `TrainResult`) is called when `stop_at`
    is reached, after `iter_<n>.pt` and `last.pt` are saved: None returns as without it; `(new_out_dir,
    new_config)` (the same recipe: only runtime fields such as `stop_at` may differ; None for the end) goes on
    in this process from the state in memory into `new_out_dir`, exactly as a run resumed there from the kept
    checkpoint would (the data stream is positional, the RNG states are the saved ones); the log and the
    trackers are opened afresh in the new folder. The result is the last segment's.
    """
    out_dir = Path(out_dir)
    use_cuda = torch.cuda.is_available() and (config.device is None or str(config.device).startswith("cuda"))
    info = distributed.setup(use_cuda)
    if pause is not None and info.enabled:
        raise TrainingError("pause (continuing a paused run in process) needs a single process, not DDP")
    try:
        with torch.random.fork_rng(devices=[torch.cuda.current_device()] if use_cuda else []):
            return _train(config, dataset, out_dir, progress, transform, info, use_cuda, superpixel_cache, pause)
    finally:
        distributed.cleanup(info)


def _train(config, dataset, out_dir, progress, transform, info, use_cuda, superpixel_cache=None,
           pause: Pause | None = None) -> TrainResult:
    config.validate(info.world_size)
    device = torch.device(config.device or (f"cuda:{info.local_rank}" if use_cuda else "cpu"))
    if config.amp and device.type != "cuda":
        raise TrainingError(f"amp={config.amp!r} needs a CUDA device (running on {device})")
    if len(dataset) == 0:
        raise TrainingError(f"dataset {getattr(dataset, 'name', '?')!r} is empty")

    resume_path = _find_resume(out_dir)
    ckpt = load_checkpoint(resume_path) if resume_path else None
    if ckpt is not None:
        _check_resumable(ckpt, config, resume_path)
    stop = config.iters if config.stop_at is None else config.stop_at
    if ckpt is not None and stop == config.iters:
        if ckpt.get("iteration", 0) >= config.iters and resume_path.name == FINAL:
            return TrainResult(resume_path, int(ckpt["iteration"]), float(ckpt.get("loss", math.nan)),
                               float(ckpt.get("seconds", 0.0)))
    elif ckpt is not None and ckpt.get("iteration", 0) >= stop:
        kept = kept_checkpoint(out_dir, stop)
        if not kept.is_file():
            raise TrainingError(f"{resume_path} is at iteration {ckpt['iteration']}, past stop_at={stop}, and "
                                f"{kept.name} was not kept; use another output folder")
        held = load_checkpoint(kept)
        return TrainResult(kept, stop, float(held.get("loss", math.nan)), float(held.get("seconds", 0.0)))

    model = _build_model(config)
    if ckpt is None and config.init:
        load_into(model, config.init, config.model, role="init checkpoint",   # any layout; builds nothing it names
                  strict=config.init_strict)
    elif ckpt is None and getattr(model, "random_init_warning", None) and info.rank == 0:
        warnings.warn(model.random_init_warning, RandomStartWarning, stacklevel=2)  # e.g. NMRF without ImageNet
    if ckpt is not None:
        load_weights(model, ckpt["model_state"], source=f"checkpoint {resume_path}")
    model.to(device)
    channels_last = config.channels_last and device.type == "cuda"
    if channels_last:
        model.to(memory_format=torch.channels_last)

    groups = parameter_groups(model, config.lr, config.weight_decay)
    optimizer = torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay, eps=config.eps)
    peaks = [g.get("lr", config.lr) for g in optimizer.param_groups]  # OneCycle peaks at each group's own rate
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=peaks, total_steps=config.iters,
                                                    pct_start=config.pct_start, anneal_strategy="cos",
                                                    cycle_momentum=False)
    scaler = torch.amp.GradScaler("cuda", enabled=config.amp == "fp16")
    start, seconds, last_loss = 0, 0.0, math.nan
    torch.manual_seed(derive_seed(config.seed, 0x747261696E, info.rank))  # "train": dropout etc. inside models
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        rng = ckpt["rng"]
        _set_rng_state(rng[info.rank] if isinstance(rng, list) and info.rank < len(rng) else rng, use_cuda)
        start, seconds, last_loss = int(ckpt["iteration"]), float(ckpt.get("seconds", 0.0)), float(ckpt.get("loss", math.nan))

    bare = model
    if info.enabled:
        if device.type == "cuda":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
            bare = model
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    runner = torch.compile(model) if config.compile else model

    transform = transform if transform is not None else _training_transform(config)
    if getattr(bare, "needs_superpixels", False):  # labels of the full-resolution left image, cut with the crop
        transform = Compose([AddSuperpixels(superpixel_cache or out_dir.parent / SUPERPIXEL_CACHE), transform])
    data = dataset.with_transform(transform)
    keep_freed_memory()  # reuse freed memory: the model's large activations (and decoding when workers == 0)

    def segment(start: int, stop: int):
        """The loader, log and trackers of iterations start..stop into out_dir (a fresh run's, also when a
        paused run goes on in process: the sampler is positional and the loader's generator freshly seeded)."""
        sampler = StreamBatchSampler(data, config.seed, config.batch_size, start, stop, info.rank, info.world_size)
        loader = DataLoader(data, batch_sampler=sampler, num_workers=config.workers, collate_fn=collate,
                            pin_memory=device.type == "cuda", generator=torch.Generator().manual_seed(config.seed),
                            worker_init_fn=init_loader_worker)
        if info.is_main:
            out_dir.mkdir(parents=True, exist_ok=True)
        log = JsonLog(out_dir / LOG, start, info.is_main)
        trackers = (open_trackers(out_dir, tensorboard=config.tensorboard, mlflow=config.mlflow,
                                  params={k: v for k, v in _plain(config.to_dict()).items() if k != "mlflow"})
                    if info.is_main else [])
        return loader, log, trackers

    autocast = (torch.autocast("cuda", dtype=AMP_DTYPES[config.amp]) if config.amp else nullcontext())

    def save(path: Path, iteration: int) -> None:
        rngs = [None] * info.world_size
        state = _rng_state(use_cuda)
        if info.enabled:
            torch.distributed.all_gather_object(rngs, state)
        else:
            rngs = [state]
        if info.is_main:
            atomic_torch_save({"model_name": config.model, "model_args": dict(config.model_args),
                               "model_state": model_state(bare), "optimizer": optimizer.state_dict(),
                               "scheduler": scheduler.state_dict(), "scaler": scaler.state_dict(),
                               "rng": rngs, "iteration": iteration, "position": iteration * config.batch_size,
                               "loss": last_loss, "seconds": seconds, "config": _plain(config.to_dict())}, path)

    model.train()
    done, resume_rng = start, None
    while True:
        if resume_rng is not None:   # where a run resumed from the kept checkpoint would set it
            _set_rng_state(resume_rng, use_cuda)
        loader, log, trackers = segment(start, stop)
        window_start, window_iters = time.perf_counter(), 0
        tick = time.perf_counter()
        try:
            for iteration, batch in zip(range(start, stop), loader):
                loss = compute_loss(runner, bare, batch, device, config.max_disp, autocast, channels_last)
                summed = distributed.all_reduce_sum(loss.detach().float().clone(), info)
                mean_loss = float(summed) / info.world_size
                if not math.isfinite(mean_loss):
                    kept = _find_resume(out_dir)
                    log.write({"iter": iteration + 1, "loss": None, "error": "non-finite loss", "time": time.time()})
                    raise TrainingError(f"non-finite loss ({mean_loss}) at iteration {iteration + 1} of {config.iters}; "
                                        f"training stopped, last good checkpoint: {kept or 'none'}")
                optimizer_step(loss, model, optimizer, scaler, config.clip_value, config.clip_mode, config.max_norm)
                lr = scheduler.get_last_lr()[0]
                scheduler.step()
                done, last_loss = iteration + 1, mean_loss
                now = time.perf_counter()
                seconds, tick = seconds + now - tick, now
                window_iters += 1
                if done % config.log_every == 0 or done == config.iters:
                    it_s = window_iters / max(now - window_start, 1e-9)
                    record = {"iter": done, "loss": mean_loss, "lr": lr, "it_s": it_s,
                              "eta_s": (config.iters - done) / it_s, "time": time.time()}
                    log.write(record)
                    for tracker in trackers:
                        tracker.log(record, done)
                    window_start, window_iters = now, 0
                if config.checkpoint_every and done % config.checkpoint_every == 0 and done < config.iters:
                    save(out_dir / LAST, done)
                if done in config.keep_at and done < stop:
                    save(kept_checkpoint(out_dir, done), done)
                if progress is not None and info.is_main:
                    progress(done, config.iters, mean_loss)
            if done < config.iters:  # paused at stop_at: the kept checkpoint, and last.pt for the continuation
                kept = kept_checkpoint(out_dir, done)
                save(kept, done)
                save(out_dir / LAST, done)
                resume_rng = _rng_state(use_cuda)
            else:
                kept = out_dir / FINAL
                save(kept, done)
                if done in config.keep_at:
                    save(kept_checkpoint(out_dir, done), done)
        except BaseException:
            for tracker in trackers:
                tracker.finish({"ok": False, "final_loss": last_loss})
            raise
        for tracker in trackers:
            tracker.finish({"ok": True, "final_loss": last_loss, "train_seconds": seconds, "checkpoint": kept})
        if done >= config.iters or pause is None:
            break
        follow = pause(TrainResult(kept, done, last_loss, seconds))
        if follow is None:
            break
        distributed.barrier(info)
        new_dir, new_config = follow
        new_config.validate(info.world_size)
        if _plain(new_config.result_fields()) != _plain(config.result_fields()):
            raise TrainingError(f"the run paused at iteration {done} in {out_dir} cannot go on into {new_dir} with "
                                f"another recipe")
        config, out_dir, start = new_config, Path(new_dir), done
        stop = config.iters if config.stop_at is None else config.stop_at
        if stop <= start:
            raise TrainingError(f"a run paused at iteration {start} cannot go on to stop_at={stop}")
    distributed.barrier(info)
    return TrainResult(kept, done, last_loss, seconds)
