"""Measured step times (`orchestrate models bench`) in the store (table `step_timings`, revision 0005), and the
closest one to a training's shape.

One row per (model, model arguments, device name, batch, crop, precision): a later measurement of the same shape
replaces the earlier one. A dry run reads them (never writes) to turn a plan's iterations into hours.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

from sqlalchemy import select

from orchestrator.store import Store
from orchestrator.store.engine import retrying
from orchestrator.store.schema import StepTiming


@dataclass(frozen=True)
class Timing:
    """One stored measurement as plain data."""

    model: str
    model_args: dict
    device: str
    device_name: str
    batch: int
    crop: tuple[int, int]
    precision: str
    steps: int
    train_step_s: float | None
    eval_s: float | None
    measured_at: float

    @property
    def pixels(self) -> int:
        return self.crop[0] * self.crop[1]

    def describe(self) -> str:
        train = f"{self.train_step_s:.3g} s/step" if self.train_step_s is not None else "no training step"
        evals = f", {self.eval_s:.3g} s/eval pair" if self.eval_s is not None else ""
        return (f"{self.model} on {self.device_name}, batch {self.batch}, crop {self.crop[0]}x{self.crop[1]}, "
                f"{self.precision}: {train}{evals} (measured {time.strftime('%Y-%m-%d', time.gmtime(self.measured_at))})")

    def as_dict(self) -> dict:
        return {"model": self.model, "model_args": self.model_args, "device": self.device,
                "device_name": self.device_name, "batch": self.batch, "crop": list(self.crop),
                "precision": self.precision, "steps": self.steps, "train_step_s": self.train_step_s,
                "eval_s": self.eval_s, "measured_at": self.measured_at}


def _args_text(args: dict | None) -> str:
    return json.dumps(dict(args or {}), sort_keys=True, separators=(",", ":"), default=str)


@retrying
def record(store: Store, m: dict) -> None:
    """Store one `stereo.timing.measure_step` result, replacing an earlier one of the same shape."""
    key = dict(model=m["model"], model_args=_args_text(m.get("model_args")), device_name=m["device_name"],
               batch=int(m["batch"]), crop_h=int(m["crop"][0]), crop_w=int(m["crop"][1]), precision=m["precision"])
    with store.session() as s:
        row = s.scalar(select(StepTiming).filter_by(**key))
        if row is None:
            row = StepTiming(**key)
            s.add(row)
        row.device, row.steps = m["device"].split(":")[0], int(m["steps"])
        row.train_step_s, row.eval_s, row.measured_at = m.get("train_step_s"), m.get("eval_s"), time.time()


@retrying
def timings(store: Store, model: str | None = None) -> list[Timing]:
    """Stored measurements (of `model`), newest first."""
    with store.session() as s:
        q = select(StepTiming).order_by(StepTiming.measured_at.desc())
        if model is not None:
            q = q.where(StepTiming.model == model)
        return [Timing(r.model, json.loads(r.model_args), r.device, r.device_name, r.batch, (r.crop_h, r.crop_w),
                       r.precision, r.steps, r.train_step_s, r.eval_s, r.measured_at) for r in s.scalars(q)]


def closest(candidates: list[Timing], model: str, model_args: dict, device: str, batch: int, crop, precision: str
            ) -> Timing | None:
    """The measurement nearest to a training of `model` at `batch` × `crop` on a `device` ("cpu"/"cuda") in
    `precision`: same model and device kind required; then the same arguments, the same precision, and the
    smallest |log| ratio of batch × pixels, newest first on ties."""
    pixels = int(batch) * int(crop[0]) * int(crop[1])
    same = [t for t in candidates if t.model == model and t.device == device]
    if not same:
        return None

    def distance(t: Timing):
        return (t.model_args != dict(model_args or {}), t.precision != precision,
                abs(math.log(pixels / max(1, t.batch * t.pixels))), -t.measured_at)
    return min(same, key=distance)


def scale(t: Timing, batch: int, crop) -> float:
    """Step seconds at `batch` × `crop` from a measurement at another shape: proportional to batch × pixels
    (convolutions and correlation volumes grow with both; the overheads that do not make this a rough figure)."""
    return t.train_step_s * (int(batch) * int(crop[0]) * int(crop[1])) / (t.batch * t.pixels)
