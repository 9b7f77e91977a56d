"""Files that are not checkpoints (text, empty, random bytes, truncated, code-carrying) are refused in one line that
says what was found and what is expected, never with torch's internals or its advice to load unsafely; and the
opt-in partial load (fine-tuning from a checkpoint with another head) loads what fits and names what does not."""
from __future__ import annotations

import collections
import json

import numpy as np
import pytest
import torch

from orchestrator.cli import main
from stereo.errors import ModelError
from stereo.models import create_model, load_into, load_model, save_checkpoint
from stereo.train import TrainConfig, train

from train_toys import one_torch_thread, shift_and_gain, synthetic_dataset  # noqa: F401 (autouse fixture)

SMALL = dict(max_disp=32, stem=8, feat=16, width=16)
EXPECTED = "expected a PyTorch checkpoint written by torch.save (a zip archive, or the older pickle format)"
NEVER = ("weights_only", "will likely succeed", "KeyError", "EOFError", "UnpicklingError", "Traceback",
         "PytorchStreamReader", "add_safe_globals")


class NotWeights:
    """A Python object inside a checkpoint: a weights-only load refuses it."""


def _good(tmp_path):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "good.pt", create_model("corr2d-s", **SMALL))


def _write_case(tmp_path, case: str):
    path = tmp_path / f"{case}.pt"
    if case == "text":
        path.write_text("model: lightstereo-s\nthis is a YAML file, not weights\n")
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "random":
        path.write_bytes(np.random.default_rng(5).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif case == "truncated-zip":
        data = _good(tmp_path).read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "truncated-pickle":
        torch.save({"w": torch.ones(64)}, tmp_path / "legacy.pt", _use_new_zipfile_serialization=False)
        data = (tmp_path / "legacy.pt").read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "code":
        torch.save({"model_state": collections.OrderedDict(w=torch.ones(2)), "extra": NotWeights()}, path)
    return path


FOUND = {"text": "(not a zip/pickle): found text ('model: lightstereo-s')",
         "empty": "(empty): found an empty file (0 bytes)",
         "random": "(not a zip/pickle): found binary data beginning ",
         "truncated-zip": "(truncated, corrupt): found a zip archive that ends early or is damaged",
         "truncated-pickle": "(truncated, corrupt): found a pickle that ends early or is damaged",
         "code": f"(not weights only): found a zip archive that names the Python object {__name__}.NotWeights"}


@pytest.mark.parametrize("case", list(FOUND))
def test_a_file_that_is_not_a_checkpoint_is_one_clear_line(tmp_path, case):
    path = _write_case(tmp_path, case)
    with pytest.raises(ModelError) as err:
        load_model(path, model_name="corr2d-s")
    text = str(err.value)
    assert text.startswith(f"checkpoint {path} cannot be read as weights {FOUND[case]}"), text
    assert text.endswith(EXPECTED) and "\n" not in text
    assert not any(bad in text for bad in NEVER), text
    assert err.value.__cause__ is None and (err.value.__context__ is None or err.value.__suppress_context__)


@pytest.mark.parametrize("case", ["text", "empty", "random", "code"])
def test_the_command_line_exits_2_with_that_line(tmp_path, capsys, case):
    path = _write_case(tmp_path, case)
    out = tmp_path / "ours.pt"
    assert main(["models", "import-checkpoint", str(path), "--model", "corr2d-s", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and FOUND[case] in err[0] and not any(bad in err[0] for bad in NEVER), err
    assert not out.exists()


def _other_head(tmp_path):
    """A checkpoint of the same trunk with another head: the last layer's tensors dropped, one tensor of another
    shape, one extra tensor."""
    torch.manual_seed(1)
    source = create_model("corr2d-s", **SMALL)
    state = dict(source.state_dict())
    keys = list(state)
    dropped = [k for k in keys if k.startswith(keys[-1].rsplit(".", 1)[0])]
    for k in dropped:
        del state[k]
    reshaped = next(k for k in keys if state.get(k) is not None and state[k].dim() == 4)
    state[reshaped] = torch.zeros(3, *state[reshaped].shape[1:])
    state["head.classifier.weight"] = torch.ones(10, 4)
    path = tmp_path / "other_head.pth"
    torch.save(state, path)
    return path, source, dropped, reshaped


def test_partial_load_is_opt_in_and_names_what_did_not_load(tmp_path, capsys):
    path, source, dropped, reshaped = _other_head(tmp_path)
    with pytest.raises(ModelError, match=r"does not match model 'corr2d-s': .*missing keys.*unexpected keys"):
        load_model(path, model_name="corr2d-s", model_args=SMALL)           # strict stays the default
    torch.manual_seed(2)
    fresh = {k: v.clone() for k, v in create_model("corr2d-s", **SMALL).state_dict().items()}
    torch.manual_seed(2)
    target = create_model("corr2d-s", **SMALL)
    assert load_into(target, path, "corr2d-s", role="init checkpoint", strict=False) == "state_dict"
    line = capsys.readouterr().err.strip().splitlines()
    assert len(line) == 1
    total = len(fresh)
    left = len(dropped) + 1
    assert f"init checkpoint {path} (state_dict layout): partial load: {total - left} of {total} tensors loaded" in line[0]
    assert f"{len(dropped)} missing ({dropped[0]}" in line[0] and "1 unexpected (head.classifier.weight)" in line[0]
    assert f"1 of another shape ({reshaped} (3," in line[0]
    for k, v in target.state_dict().items():
        expected = fresh[k] if (k in dropped or k == reshaped) else source.state_dict()[k]
        assert torch.equal(v, expected), k
    nothing = tmp_path / "nothing.pth"
    torch.save({"other.weight": torch.ones(2)}, nothing)
    with pytest.raises(ModelError, match="no tensor fits model 'corr2d-s' by name and shape"):
        load_into(target, nothing, "corr2d-s", strict=False)


def test_training_and_import_take_partial(tmp_path, capsys):
    path, source, dropped, reshaped = _other_head(tmp_path)
    data = synthetic_dataset(2, 32, 64, 32)
    base = dict(model="corr2d-s", model_args=SMALL, iters=1, batch_size=2, crop=(32, 64), lr=1e-12, workers=0,
                log_every=1, checkpoint_every=0, init=str(path))
    with pytest.raises(ModelError, match="does not match model"):
        train(TrainConfig(**base), data, tmp_path / "strict", transform=shift_and_gain)
    train(TrainConfig(**base, init_strict=False), data, tmp_path / "partial", transform=shift_and_gain)
    assert "partial load:" in capsys.readouterr().err
    tuned = torch.load(tmp_path / "partial" / "final.pt", weights_only=True)
    assert tuned["config"]["init_strict"] is False
    key = next(k for k in source.state_dict() if k not in dropped + [reshaped]
               and source.state_dict()[k].is_floating_point()
               and "running" not in k and source.state_dict()[k].dim() == 4)
    assert torch.allclose(tuned["model_state"][key], source.state_dict()[key], atol=1e-6)

    out = tmp_path / "ours.pt"
    args = ["models", "import-checkpoint", str(path), "--model", "corr2d-s", "--model-args", json.dumps(SMALL),
            "--out", str(out)]
    assert main(args) == 2 and not out.exists()
    capsys.readouterr()
    assert main(args + ["--partial", "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["provenance"]["partial"] is True and "partial load:" in captured.err
    again = load_model(out)                        # the converted file loads strictly (e.g. as pretrain.checkpoint)
    assert torch.equal(again.state_dict()[key], source.state_dict()[key])
    assert main(["train", "--model", "corr2d-s", "--format", "kitti2015", "--root", str(tmp_path), "--iters", "1",
                 "--out", str(tmp_path / "x"), "--partial"]) == 2
    assert "--partial needs --init" in capsys.readouterr().err


def test_pretrain_strict_false_fine_tunes_from_a_checkpoint_with_another_head(tmp_path, capsys):
    """`pretrain: {checkpoint: F, strict: false}`: refused while strict (the default); partial, the pretrain node
    loads what fits, names the rest in its log, and the fine-tunes start from that model; the node key changes."""
    from orchestrator.config import load_config
    from orchestrator.planning.plan import Planner
    from orchestrator.running.jobs import PARTIAL_PRETRAIN
    from orchestrator_data import tiny_experiment

    path, source, dropped, reshaped = _other_head(tmp_path)
    extra = {"model": {"name": "corr2d-s", "args": SMALL}, "pretrain": {"label": "SF", "checkpoint": str(path)}}
    kw = dict(train=("alpha",), benchmarks=(("bench1", "eth3d"),), iters=1, slots=1)
    strict = tiny_experiment(tmp_path, name="strict", extra=extra, **kw)
    assert main(["--config", str(strict), "rank"]) == 2
    assert "does not fit the configured model 'corr2d-s'" in capsys.readouterr().err

    partial = tiny_experiment(tmp_path, name="partial", extra={**extra, "pretrain.strict": False}, **kw)
    assert main(["--config", str(partial), "rank", "--json"]) == 0, capsys.readouterr().err
    capsys.readouterr()
    node = Planner(load_config(partial)).pretrain()
    assert node.inputs["strict"] is False and node.inputs["seed"] == 0    # in the key: they decide the result
    loaded = list((tmp_path / "results" / "runs").glob(f"{node.key}*/{PARTIAL_PRETRAIN}"))
    assert len(loaded) == 1
    state = torch.load(loaded[0], weights_only=True)
    assert state["provenance"]["partial"] is True
    torch.manual_seed(0)                                              # the experiment's seed
    fresh = create_model("corr2d-s", **SMALL).state_dict()
    for k, v in state["model_state"].items():
        expected = fresh[k] if (k in dropped or k == reshaped) else source.state_dict()[k]
        assert torch.equal(v, expected), k
    log = "\n".join(p.read_text(errors="replace") for p in loaded[0].parent.glob("*.log"))
    assert f"{len(dropped)} missing ({dropped[0]}" in log and "1 unexpected (head.classifier.weight)" in log, log

    scratch = tiny_experiment(tmp_path, name="scratch", extra={"pretrain.strict": False}, **kw)
    assert main(["--config", str(scratch), "config", "check"]) == 2
    assert "pretrain.strict" in capsys.readouterr().err
