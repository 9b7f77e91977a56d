"""The `model:` / `models:` sections: registered models with arguments, or external trainers as commands."""
from __future__ import annotations

from orchestrator.config.keys import Key, Section
from orchestrator.config.model import ModelConfig
from orchestrator.config.reader import Reader

def _command(doc: str) -> Key:
    return Key(doc + ": an argument list with {placeholders}, or one string split like a shell (never run by one)",
               ("array", "string"), nullable=True, items=Key("one argument", ("string", "number")),
               schema={"minItems": 1, "minLength": 1})


def _registered_model() -> dict:
    """Without `target` or an external command, `name` is a registered model (checked before a run starts)."""
    from stereo.models import list_models
    models = list_models()
    return {"if": {"not": {"anyOf": [{"required": ["target"]}, {"required": ["train_command"]}]}},
            "then": {"properties": {"name": {"enum": list(models), "enumDescriptions": list(models.values())}}}}


MODEL = Section("The model to fine-tune: a registered name with arguments, a factory by import path (target), or "
                "an external trainer given as commands.", {
    "name": Key("a registered model (`orchestrate models list`), or any name with target or train_command",
                "string", required=True),
    "args": Key("the model's keyword arguments", "object", nullable=True),
    "target": Key("a user model factory by import path, package.module:callable", "string", nullable=True),
    "train_command": _command("external trainer ({train_list} {init} {iters} {out})"),
    "predict_command": _command("external predictor ({images_list} {pred_dir} {checkpoint})"),
    "decoder": Key("how an external predict_command's outputs are read (default pfm)", "string", nullable=True),
    "label": Key("short name in tables and node names (default: name); in no key", "string", nullable=True),
}, rules=({"dependentRequired": {"train_command": ["predict_command"], "predict_command": ["train_command"]}},
          _registered_model), name="model")

MODEL_ENTRY = MODEL.plus({
    "pretrain": Key("this model's own SceneFlow checkpoint (instead of the common pretrain)", nullable=True,
                    section=Section("This model's own initial checkpoint.", {
                        "checkpoint": Key("a checkpoint file, relative to this file", "string", required=True)})),
}, doc="One model of the experiment (the first ranks the datasets).", name="model_entry")


def parse_model(r: Reader, value, path, *, entry: bool = False) -> ModelConfig:
    """A `model:` block, or (`entry`) one item of `models:`, which may also name its own pretrain checkpoint."""
    v = r.section(value, path, MODEL_ENTRY if entry else MODEL)
    checkpoint = None
    if v.get("pretrain") is not None:
        pre = r.section(v["pretrain"], path + ("pretrain",), MODEL_ENTRY.keys["pretrain"].section)
        checkpoint = r.path(pre["checkpoint"], path + ("pretrain", "checkpoint"))
    train_cmd = None if v.get("train_command") is None else r.command(v["train_command"], path + ("train_command",))
    pred_cmd = None if v.get("predict_command") is None else r.command(v["predict_command"],
                                                                       path + ("predict_command",))
    if (train_cmd is None) != (pred_cmd is None):
        r.fail(path, "an external model needs both train_command and predict_command")
    return ModelConfig(name=r.string(v["name"], path + ("name",)),
                       args=dict(r.typed(v.get("args") or {}, path + ("args",), dict, "a mapping")),
                       target=None if v.get("target") is None else r.string(v["target"], path + ("target",)),
                       train_command=train_cmd, predict_command=pred_cmd,
                       decoder=None if v.get("decoder") is None else r.string(v["decoder"], path + ("decoder",)),
                       label=None if v.get("label") is None else r.string(v["label"], path + ("label",)),
                       pretrain_checkpoint=checkpoint)


def parse_models(r: Reader, top: dict, pretrain_checkpoint: bool) -> tuple[ModelConfig, ...]:
    """`model:` (one) or `models:` (a list, the first is the ranking model); labels unique, no model twice."""
    if ("model" in top) == ("models" in top):
        r.fail((), "give exactly one of model: (one model) or models: (a list of models)")
    if "model" in top:
        return (parse_model(r, top["model"], ("model",)),)
    items = r.typed(top["models"], ("models",), list, "a list of models")
    if not items:
        r.fail(("models",), "no models")
    models = tuple(parse_model(r, m, ("models", i), entry=True) for i, m in enumerate(items))
    seen: dict[str, int] = {}
    for i, m in enumerate(models):
        ident = m.display.lower()
        if ident in seen:
            r.fail(("models", i, "label"), f"model label {m.display!r} used twice (models[{seen[ident]}]); give "
                                           "each entry its own label")
        seen[ident] = i
        for j, other in enumerate(models[:i]):
            if other.to_spec() == m.to_spec() and other.pretrain_checkpoint == m.pretrain_checkpoint:
                r.fail(("models", i), f"models[{i}] is the same model as models[{j}] (same name, arguments and "
                                      "pretrain): its runs would be the same nodes")
        if pretrain_checkpoint and len(models) > 1 and m.pretrain_checkpoint is None:
            r.fail(("models", i), f"model {m.display!r}: pretrain.checkpoint is one model's file; with several "
                                  f"models give each its own models[{i}].pretrain.checkpoint (or train them all "
                                  "from pretrain.dataset)")
    return models
