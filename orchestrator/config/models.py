"""The `model:` / `models:` sections: registered models with arguments, or external trainers as commands."""
from __future__ import annotations

from orchestrator.config.model import ModelConfig
from orchestrator.config.reader import Reader

MODEL_KEYS = ("name", "args", "target", "train_command", "predict_command", "decoder", "label")


def parse_model(r: Reader, value, path, *, entry: bool = False) -> ModelConfig:
    """A `model:` block, or (`entry`) one item of `models:`, which may also name its own pretrain checkpoint."""
    v = r.mapping(value, path, MODEL_KEYS + (("pretrain",) if entry else ()), required=("name",))
    checkpoint = None
    if v.get("pretrain") is not None:
        pre = r.mapping(v["pretrain"], path + ("pretrain",), ("checkpoint",), required=("checkpoint",))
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
