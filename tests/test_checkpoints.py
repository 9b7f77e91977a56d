"""Checkpoint layouts (ours, OpenStereo's, plain state dicts, DDP prefix), strict loading, bad files, and
"a checkpoint is data": loading never imports code named in a file — through the library, `orchestrate evaluate`,
`orchestrate train --init` and the jobs a `pretrain.checkpoint` feeds."""
from __future__ import annotations

import sys

import pytest
import torch

from orchestrator.cli import main
from orchestrator.running.jobs import run_node
from stereo.errors import ModelError
from stereo.models import create_model, load_into, load_model, save_checkpoint
from stereo.models.checkpoint import detect_layout, read_file
from orchestrator_data import tiny_experiment, write_list_dataset
from train_toys import one_torch_thread  # noqa: F401 (autouse fixture)

TINY = dict(max_disp=32, stem=8, feat=16, width=8)


def tiny(seed=0):
    torch.manual_seed(seed)
    model = create_model("corr2d-s", **TINY).eval()
    for p in model.parameters():
        p.data.normal_(0, 0.1)
    return model


def openstereo_file(path, state, ddp=False):
    """What OpenStereo's trainer writes: a plain dict with the bare model's state under `model_state`."""
    state = {("module." + k if ddp else k): v for k, v in state.items()}
    torch.save({"epoch": 89, "model_state": state, "optimizer_state": {}, "scheduler_state": {},
                "scaler_state": None}, path)
    return path


@pytest.mark.parametrize("layout", ["stereo", "openstereo", "openstereo-ddp", "openstereo-model-key", "state_dict",
                                    "state_dict-ddp"])
def test_every_layout_loads_strictly_into_the_named_model(tmp_path, layout):
    source = tiny()
    state = source.state_dict()
    path = tmp_path / "w.pth"
    if layout == "stereo":
        save_checkpoint(path, source)
    elif layout.startswith("openstereo"):
        if layout == "openstereo-model-key":
            torch.save({"epoch": 1, "model": state}, path)
        else:
            openstereo_file(path, state, ddp=layout.endswith("ddp"))
    else:
        torch.save({("module." + k if layout.endswith("ddp") else k): v for k, v in state.items()}, path)
    found = detect_layout(read_file(path), path)[0]
    assert found == layout.split("-")[0]
    model = load_model(path, model_name="corr2d-s", model_args=TINY)
    assert not model.training
    for k, v in state.items():
        assert torch.equal(model.state_dict()[k], v), k
    x = torch.randn(1, 3, 32, 64)
    with torch.no_grad():
        assert torch.equal(model(x, x), source(x, x))


def test_mismatches_name_the_file_and_the_first_keys(tmp_path):
    state = tiny().state_dict()
    keys = list(state)
    extra = openstereo_file(tmp_path / "extra.pth", {**state, "head.weight": torch.zeros(2)})
    with pytest.raises(ModelError, match=r"extra.pth \(openstereo layout\) does not match model 'corr2d-s': "
                                         r"1 unexpected keys \(head.weight\)"):
        load_model(extra, model_name="corr2d-s", model_args=TINY)
    missing = openstereo_file(tmp_path / "missing.pth", {k: v for k, v in state.items() if k != keys[3]})
    with pytest.raises(ModelError, match=rf"missing.pth .*1 missing keys \({keys[3]}\)"):
        load_model(missing, model_name="corr2d-s", model_args=TINY)
    wider = create_model("corr2d-s", **{**TINY, "feat": 24}).state_dict()
    other = openstereo_file(tmp_path / "other.pth", wider)
    with pytest.raises(ModelError, match=r"other.pth .*shape mismatches \(features.down.0.body.0.0.weight "
                                         r"\(24, 8, 3, 3\) vs model \(16, 8, 3, 3\)"):
        load_model(other, model_name="corr2d-s", model_args=TINY)


def test_another_model_or_variant_is_refused(tmp_path):
    own = save_checkpoint(tmp_path / "s.pt", tiny())
    with pytest.raises(ModelError, match=r"s.pt holds model 'corr2d-s', not 'corr2d-l'"):
        load_model(own, model_name="corr2d-l")
    m_state = create_model("lightstereo-m").state_dict()       # an OpenStereo LightStereo-M file
    m_file = openstereo_file(tmp_path / "lightstereo_m.pth", m_state)
    with pytest.raises(ModelError, match=r"lightstereo_m.pth \(openstereo layout\) does not match model "
                                         r"'lightstereo-s': .*unexpected keys \(cost_agg.conv0.1.pwconv.0.weight"):
        load_model(m_file, model_name="lightstereo-s")


def test_truncated_and_unknown_files(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", tiny())
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ModelError, match=r"checkpoint .*cut.pt cannot be read as weights \(truncated, corrupt"):
        load_model(cut, model_name="corr2d-s")
    torch.save([torch.zeros(2)], tmp_path / "list.pt")
    with pytest.raises(ModelError, match=r"list.pt holds no model weights in a known layout .*found list"):
        load_model(tmp_path / "list.pt", model_name="corr2d-s")


def code_carrying_checkpoint(tmp_path, monkeypatch):
    """A checkpoint naming an import-path model whose module, if ever imported, leaves a mark on disk."""
    mark = tmp_path / "IMPORTED"
    (tmp_path / "sideeffect_model.py").write_text(
        f"open({str(mark)!r}, 'w').write('imported')\n"
        "def build(**args):\n    raise SystemExit('called')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    state = tiny().state_dict()
    path = tmp_path / "evil.pt"
    torch.save({"model_name": "sideeffect_model:build", "model_args": {}, "model_state": state}, path)
    return path, mark


def test_a_checkpoint_naming_an_import_path_is_never_imported(tmp_path, monkeypatch, capsys):
    path, mark = code_carrying_checkpoint(tmp_path, monkeypatch)
    with pytest.raises(ModelError, match="names the import-path model 'sideeffect_model:build'; a checkpoint "
                                         "never decides what code runs"):
        load_model(path)
    with pytest.raises(ModelError, match="holds model 'sideeffect_model:build', not 'corr2d-s'"):
        load_model(path, model_name="corr2d-s", model_args=TINY)
    model = create_model("corr2d-s", **TINY)
    with pytest.raises(ModelError, match="holds model 'sideeffect_model:build', not 'corr2d-s'"):
        load_into(model, path, "corr2d-s", role="init checkpoint")
    args = ["evaluate", "--format", "middlebury", "--root", str(tmp_path), "--checkpoint", str(path)]
    assert main(args) == 2
    assert "never decides what code runs" in capsys.readouterr().err
    assert main(args + ["--model", "corr2d-s"]) == 2
    assert "holds model 'sideeffect_model:build', not 'corr2d-s'" in capsys.readouterr().err
    torch.save({"model_name": "sideeffect_model:build", "model_args": {"target": "sideeffect_model:build"},
                "model_state": tiny().state_dict()}, path)                   # the import path smuggled in as an argument
    assert main(args + ["--model", "target"]) == 2
    assert "model 'target' needs target='package.module:callable'" in capsys.readouterr().err
    assert not mark.exists() and "sideeffect_model" not in sys.modules


def test_train_init_takes_an_openstereo_file(tmp_path, capsys):
    start = tiny(5)
    init = openstereo_file(tmp_path / "sf.pth", start.state_dict(), ddp=True)
    data = write_list_dataset(tmp_path / "data", n=2)

    def train(init_file, out):
        return main(["train", "--model", "corr2d-s", "--model-args", '{"max_disp": 32, "stem": 8, "feat": 16, '
                     '"width": 8}', "--format", "list", "--root", str(data), "--decoder", "pfm", "--iters", "1",
                     "--batch-size", "1", "--crop", "32x64", "--workers", "0", "--lr", "1e-12",
                     "--init", str(init_file), "--out", str(out), "--json"])

    assert train(init, tmp_path / "run") == 0, capsys.readouterr().err
    tuned = torch.load(tmp_path / "run" / "final.pt", weights_only=True)["model_state"]
    for k, v in start.state_dict().items():
        if v.is_floating_point() and "running" not in k:
            assert torch.allclose(tuned[k], v, atol=1e-6), k
    other = save_checkpoint(tmp_path / "gwc.pt", create_model("gwcnet", max_disp=32, base=8, groups=8,
                                                                 volume_channels=8, hourglasses=1))
    capsys.readouterr()
    assert train(other, tmp_path / "run2") == 2
    assert "gwc.pt holds model 'gwcnet', not 'corr2d-s'" in capsys.readouterr().err


# --- orchestrate models list | import-checkpoint ---

def test_models_list_json(capsys):
    from conftest import require
    from openstereo_reference import REFERENCE, manifest
    require(REFERENCE.is_dir(), f"OpenStereo reference files at {REFERENCE}")
    assert main(["models", "list", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    rows = {r["name"]: r for r in __import__("json").loads(out)["models"]}
    assert rows["lightstereo-s"]["parameters"] == manifest("lightstereo_s")["total_parameter_count"]
    assert rows["lightstereo-lx"]["parameters"] == manifest("lightstereo_lx")["total_parameter_count"]
    assert rows["lightstereo-s"]["layouts"] == ["stereo", "openstereo", "state_dict"]
    assert rows["sgbm"]["parameters"] == 0 and rows["sgbm"]["layouts"] == []
    assert rows["corr2d-s"]["description"]


def test_import_checkpoint_writes_our_format_with_provenance(tmp_path, capsys):
    import hashlib
    import json
    source = tiny(7)
    src = openstereo_file(tmp_path / "zoo.pth", source.state_dict(), ddp=True)
    dst = tmp_path / "out" / "ours.pt"
    code = main(["models", "import-checkpoint", str(src), "--model", "corr2d-s", "--model-args", json.dumps(TINY),
                 "--out", str(dst), "--json"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    expected_sha = hashlib.sha256(src.read_bytes()).hexdigest()
    assert summary["provenance"] == {"source": str(src.resolve()), "sha256": expected_sha, "layout": "openstereo"}
    saved = torch.load(dst, weights_only=True)
    assert saved["model_name"] == "corr2d-s" and saved["model_args"] == TINY
    assert saved["provenance"]["sha256"] == expected_sha
    loaded = load_model(dst)                                   # our format: no --model needed any more
    for k, v in source.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


@pytest.mark.parametrize("case", ["mismatch", "truncated", "exists", "unknown-model"])
def test_import_checkpoint_bad_input_writes_nothing(tmp_path, capsys, case):
    src = openstereo_file(tmp_path / "zoo.pth", tiny().state_dict())
    dst = tmp_path / "ours.pt"
    model, message = "corr2d-s", "does not match model 'corr2d-s'"        # default arguments: other shapes
    if case == "truncated":
        src.write_bytes(src.read_bytes()[:1000])
        message = "zoo.pth cannot be read as weights"
    elif case == "exists":
        dst.write_bytes(b"keep me")
        message = "ours.pt exists"
    elif case == "unknown-model":
        model, message = "nope", "unknown model 'nope'"
    assert main(["models", "import-checkpoint", str(src), "--model", model, "--out", str(dst)]) == 2
    assert message in capsys.readouterr().err
    assert (dst.read_bytes() == b"keep me") if case == "exists" else not dst.exists()
    assert not list(tmp_path.glob(".ours.pt.*"))


def test_an_import_path_model_comes_from_the_configuration_only(tmp_path):
    model = create_model("train_toys:tiny_stereo", max_disp=8)
    path = save_checkpoint(tmp_path / "toy.pt", model)
    assert torch.load(path, weights_only=True)["model_name"] == "train_toys:tiny_stereo"
    with pytest.raises(ModelError, match="never decides what code runs"):
        load_model(path)                                      # the file alone: refused
    loaded = load_model(path, model_name="target", model_args={"target": "train_toys:tiny_stereo", "max_disp": 8})
    for k, v in model.state_dict().items():                   # the configuration's own entry: built and loaded
        assert torch.equal(loaded.state_dict()[k], v)


def test_a_pretrain_checkpoint_of_another_model_is_refused_before_anything_runs(tmp_path, capsys):
    other = save_checkpoint(tmp_path / "sf.pt", create_model("corr2d-l", **TINY))
    config = tiny_experiment(tmp_path, extra={"pretrain": {"label": "SF", "checkpoint": str(other)}})
    assert main(["--config", str(config), "rank"]) == 2
    err = capsys.readouterr().err
    assert "pretrain.checkpoint" in err and "sf.pt holds model 'corr2d-l', not the configured 'corr2d-s'" in err
    assert not (tmp_path / "results" / "runs").exists()
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not weights")
    config = tiny_experiment(tmp_path, name="junk", extra={"pretrain": {"label": "SF", "checkpoint": str(junk)}})
    assert main(["--config", str(config), "rank"]) == 2
    assert "pretrain.checkpoint: checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("layout", ["state_dict", "openstereo", "stereo-variant"])
def test_a_pretrain_checkpoint_whose_keys_or_shapes_do_not_fit_is_refused_before_anything_runs(tmp_path, capsys,
                                                                                                layout):
    """A plain state dict (no model name recorded) of another model, an OpenStereo file of another variant, and
    our own file of the same model with other widths: exit 2 naming the key, nothing stored or started."""
    other = create_model("corr2d-l", **TINY).state_dict()
    path = tmp_path / f"{layout}.pt"
    if layout == "state_dict":
        torch.save(other, path)
    elif layout == "openstereo":
        openstereo_file(path, other, ddp=True)
    else:
        save_checkpoint(path, create_model("corr2d-s", **dict(TINY, feat=24)))
    config = tiny_experiment(tmp_path, extra={"model": {"name": "corr2d-s", "args": TINY},
                                              "pretrain": {"label": "SF", "checkpoint": str(path)}})
    assert main(["--config", str(config), "rank"]) == 2
    err = capsys.readouterr().err
    assert f"pretrain.checkpoint {path}" in err and "does not fit the configured model 'corr2d-s'" in err, err
    assert ("missing keys" in err or "unexpected keys" in err or "shape mismatches" in err) and "Traceback" not in err
    assert not (tmp_path / "results" / "runs").exists() and not (tmp_path / "results" / "experiments.db").exists()
    good = tmp_path / "good.pt"
    torch.save(create_model("corr2d-s", **TINY).state_dict(), good)        # the same file of the right model
    config = tiny_experiment(tmp_path, name="good", extra={"model": {"name": "corr2d-s", "args": TINY},
                                                           "pretrain": {"label": "SF", "checkpoint": str(good)}})
    assert main(["--config", str(config), "rank", "--dry-run"]) == 0
