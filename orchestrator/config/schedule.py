"""The `schedule` section: one training schedule per kind (pretrain, finetune, mix), its trainer arguments and
its gradient clipping."""
from __future__ import annotations

import dataclasses

from orchestrator.config.errors import fmt_path
from orchestrator.config.keys import Key, Section
from orchestrator.config.model import CLIP_MODES, DEFAULT_CLIP, ScheduleConfig
from orchestrator.config.reader import Reader

CLIP = Section("Gradient clipping of this schedule (default per kind: value 0.1 for pretrain and mix, norm 1.0 "
               "for finetune).", {
    "mode": Key("clip each gradient value, the global norm, or nothing", "string", required=True,
                enum=CLIP_MODES),
    "max": Key("the threshold (default 0.1 for value, 1.0 for norm)", "number", nullable=True,
               schema={"exclusiveMinimum": 0}),
}, rules=({"if": {"properties": {"mode": {"const": "none"}}, "required": ["mode"]},
           "then": {"properties": {"max": {"type": "null"}}}},))

# training options the orchestrator sets itself, and those the schedule block has its own key for
RESERVED_ARGS = {"seed": "the top-level seed", "model": "model.name", "model_args": "model.args",
                 "init": "the pretrained model (pretrain)"}
SCHEDULE_OWN_KEYS = ("iters", "batch_size", "lr", "crop", "checkpoint_every")
_CLIP_ARGS = ("clip_mode", "clip_value", "max_norm")


def _training_options() -> dict:
    """`args` may name any other field of `stereo.train.TrainConfig` (checked before a run starts)."""
    from stereo.train import TrainConfig  # torch: the configuration loads without it
    names = [f.name for f in dataclasses.fields(TrainConfig)
             if f.name not in RESERVED_ARGS and f.name not in SCHEDULE_OWN_KEYS]
    return {"propertyNames": {"enum": names}}


SCHEDULE = Section("One training schedule: iterations and the trainer arguments that differ from the defaults.", {
    "iters": Key("training iterations", "integer", required=True, schema={"minimum": 1}),
    "batch_size": Key("samples per iteration (default 16)", "integer", schema={"minimum": 1}),
    "lr": Key("peak learning rate (default: the trainer's)", "number", nullable=True,
              schema={"exclusiveMinimum": 0}),
    "crop": Key("training crop [height, width] in pixels", "array", nullable=True,
                items=Key("pixels", "integer", schema={"minimum": 1}), schema={"minItems": 2, "maxItems": 2}),
    "checkpoint_every": Key("iterations between checkpoints (runtime only: not part of a node's key)", "integer",
                            nullable=True, schema={"minimum": 1}),
    "args": Key("any other option of stereo.train.TrainConfig (workers, log_every, weight_decay, ...)", "object",
                nullable=True, schema=_training_options),
    "clip": Key("gradient clipping: {mode: value|norm|none, max: X}", section=CLIP, nullable=True),
}, rules=({"not": {"required": ["clip", "args"],
                   "properties": {"clip": {"type": "object"},
                                  "args": {"anyOf": [{"required": [k]} for k in _CLIP_ARGS]}}}},),
    name="schedule")

SCHEDULES = Section("The training schedules per node kind.", {
    "pretrain": Key("SceneFlow pre-training (needed with pretrain.dataset)", section=SCHEDULE, nullable=True),
    "finetune": Key("one fine-tune per training dataset (rank)", section=SCHEDULE, required=True),
    "mix": Key("the cumulative mixes MIX_1..MIX_K", section=SCHEDULE, required=True),
})


def parse_clip(r: Reader, v: dict, path, kind: str, args: dict) -> tuple[str, float | None] | None:
    """The schedule's clipping: `clip: {mode: value|norm|none, max: X}`, else the kind's default (unless
    `args` sets the trainer's clip fields itself)."""
    given = v.get("clip")
    if given is None:
        if set(_CLIP_ARGS) & set(args):
            return None
        return DEFAULT_CLIP.get(kind)
    if set(_CLIP_ARGS) & set(args):
        r.fail(path + ("clip",), "give clipping either as clip or as args.clip_mode/clip_value/max_norm, not both")
    c = r.section(given, path + ("clip",), CLIP)
    mode = r.string(c["mode"], path + ("clip", "mode"))
    if mode not in CLIP_MODES:
        r.fail(path + ("clip", "mode"), f"expected one of {', '.join(CLIP_MODES)}, got {mode!r}")
    if mode == "none":
        if c.get("max") is not None:
            r.fail(path + ("clip", "max"), "mode none takes no max")
        return ("none", None)
    default = 0.1 if mode == "value" else 1.0
    return (mode, default if c.get("max") is None else r.number(c["max"], path + ("clip", "max"), positive=True))


def parse_schedule(r: Reader, value, path, kind: str = "") -> ScheduleConfig:
    v = r.section(value, path, SCHEDULE)
    args = schedule_args(r, v.get("args"), path + ("args",))
    crop = v.get("crop")
    if crop is not None:
        if not (isinstance(crop, list) and len(crop) == 2 and all(isinstance(c, int) and not isinstance(c, bool)
                                                                  and c > 0 for c in crop)):
            r.fail(path + ("crop",), f"expected [height, width] in pixels, got {crop!r}")
        crop = (crop[0], crop[1])
    return ScheduleConfig(
        iters=r.integer(v["iters"], path + ("iters",), minimum=1),
        batch_size=r.integer(v.get("batch_size", 16), path + ("batch_size",), minimum=1),
        lr=None if v.get("lr") is None else r.number(v["lr"], path + ("lr",), positive=True),
        crop=crop,
        checkpoint_every=None if v.get("checkpoint_every") is None else
        r.integer(v["checkpoint_every"], path + ("checkpoint_every",), minimum=1),
        args=args, clip=parse_clip(r, v, path, kind, args))



def schedule_args(r: Reader, value, path) -> dict:
    args = dict(r.typed(value or {}, path, dict, "a mapping"))
    for key in args:
        if key in RESERVED_ARGS:
            r.fail(path + (key,), f"{key!r} is set by the orchestrator from {RESERVED_ARGS[key]}, not per schedule")
        if key in SCHEDULE_OWN_KEYS:
            r.fail(path + (key,), f"{key!r} is a key of the schedule itself: write "
                                  f"{fmt_path(path[:-1] + (key,))}, not {fmt_path(path + (key,))}")
    return args
