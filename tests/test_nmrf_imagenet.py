"""NMRF-SwinT's ImageNet start (`backbone_weights: FILE`): timm's and the original Swin release's layouts load into
the backbone tensor for tensor (and compute timm's stage outputs), a Swin of another size is refused in one line,
and training from random weights warns once."""
from __future__ import annotations

import warnings

import pytest
import torch

from orchestrator.cli import main
from stereo.errors import ModelError
from stereo.models import create_model, load_model, save_checkpoint
from stereo.models.timm_import import import_timm


def _random_timm(name: str, seed: int = 0):
    """A timm Swin with random weights (no download): every tensor drawn again, so no value is an init default."""
    model = import_timm().create_model(name, pretrained=False)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.05)
    return model.eval()


def _timm_to_ours(key: str) -> str | None:
    """Where a timm Swin-T key lives in NMRF's backbone (None: the classifier), written out independently of the
    loader: timm merges patches at the start of stage i+1, the original release (ours) at the end of stage i."""
    if key.startswith(("norm.", "head.")):
        return None
    parts = key.split(".")
    if parts[0] == "layers" and parts[2] == "downsample":
        parts[1] = str(int(parts[1]) - 1)
    return ".".join(parts)


@pytest.fixture(scope="module")
def timm_swin_t():
    return _random_timm("swin_tiny_patch4_window7_224")


def test_timm_layout_loads_every_backbone_tensor(tmp_path, timm_swin_t):
    path = tmp_path / "swin_tiny_patch4_window7_224.pth"
    torch.save(timm_swin_t.state_dict(), path)
    model = create_model("nmrf-swint", backbone_weights=str(path))
    own = model.image_encoder.backbone.state_dict()
    loaded = 0
    for key, value in timm_swin_t.state_dict().items():
        ours = _timm_to_ours(key)
        if ours is not None:
            assert torch.equal(own[ours], value), key
            loaded += 1
    params = [k for k in own if not k.endswith("relative_position_index")]
    assert loaded == len(params) == 169
    assert model.random_init_warning is None
    # the same attention windows: our computed index equals timm's, and the backbone computes timm's stages
    assert torch.equal(own["layers.2.blocks.3.attn.relative_position_index"],
                       timm_swin_t.layers[2].blocks[3].attn.relative_position_index.long())
    # At 224 px timm drops the shift of the last (7×7) stage; NMRF's detection-style Swin shifts with a mask at
    # any size. At 448 px both shift everywhere: timm's network with the file's weights computes our stages.
    wide = import_timm().create_model("swin_tiny_patch4_window7_224", pretrained=False, img_size=448)
    wide.load_state_dict(timm_swin_t.state_dict())
    model.eval()    # no stochastic depth
    image = torch.randn(1, 3, 448, 448, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ours = model.image_encoder.backbone(image)
        x = wide.eval().patch_embed(image)
        for stage, out in zip(wide.layers, ours):
            x = stage(x)       # B×H×W×C
            # float32 reassociation (timm may use fused attention): agreement to 1e-4 of unit-scale features
            torch.testing.assert_close(out, x.permute(0, 3, 1, 2), atol=1e-4, rtol=1e-4)
    # the file only chose the start: a checkpoint of the model loads without it
    saved = save_checkpoint(tmp_path / "nmrf.pt", model)
    path.unlink()
    again = load_model(saved)
    assert torch.equal(again.image_encoder.backbone.patch_embed.proj.weight, own["patch_embed.proj.weight"])


def test_original_release_layout_loads(tmp_path, timm_swin_t):
    """Microsoft's file: weights under `model`, merging at the end of a stage, index and mask buffers saved."""
    state = {}
    for key, value in timm_swin_t.state_dict().items():
        ours = _timm_to_ours(key)
        state[ours if ours is not None else key.replace("head.fc.", "head.")] = value
    for i, depth in enumerate((2, 2, 6, 2)):
        for b in range(depth):
            state[f"layers.{i}.blocks.{b}.attn.relative_position_index"] = torch.zeros(49, 49, dtype=torch.long)
            if b % 2:
                state[f"layers.{i}.blocks.{b}.attn_mask"] = torch.full((64 >> (2 * i) or 1, 49, 49), -100.0)
    path = tmp_path / "swin_tiny_patch4_window7_224.pth"
    torch.save({"model": state}, path)
    model = create_model("nmrf-swint", backbone_weights=str(path))
    own = model.image_encoder.backbone.state_dict()
    for key, value in state.items():
        if key.endswith(("relative_position_index", "attn_mask")) or key.startswith(("norm.", "head.")):
            continue
        assert torch.equal(own[key], value), key
    # the file's index buffers (zeros here) are ignored: ours stays the computed one
    assert own["layers.0.blocks.0.attn.relative_position_index"].max() == 168


def test_a_swin_of_another_size_is_refused_in_one_line(tmp_path, capsys):
    small = import_timm().create_model("swin_small_patch4_window7_224", pretrained=False)
    path = tmp_path / "swin_small.pth"
    torch.save(small.state_dict(), path)
    with pytest.raises(ModelError) as err:
        create_model("nmrf-swint", backbone_weights=str(path))
    text = str(err.value)
    assert "\n" not in text and str(path) in text
    assert "holds Swin-S (embed 96, depths 2-2-18-2)" in text and "NMRF's Swin-T" in text
    assert "156 unexpected keys (layers.2.blocks.6." in text   # 12 more blocks × 13 tensors
    out = tmp_path / "run"
    code = main(["--results", str(tmp_path / "results"), "train", "--model", "nmrf-swint",
                 "--model-args", f'{{"backbone_weights": "{path}"}}', "--format", "kitti2015",
                 "--root", str(tmp_path / "nowhere"), "--iters", "1", "--out", str(out)])
    err_text = capsys.readouterr().err
    assert code == 2, err_text
    lines = err_text.strip().splitlines()
    assert len(lines) == 1 and "holds Swin-S" in lines[0] and "Traceback" not in err_text
    assert not out.exists()


def test_not_a_state_dict_is_refused(tmp_path):
    path = tmp_path / "swin.pth"
    torch.save({"epoch": 3, "config": "x"}, path)
    with pytest.raises(ModelError, match=r"backbone weights .*swin.pth hold no Swin state dict"):
        create_model("nmrf-swint", backbone_weights=str(path))


@pytest.mark.slow
def test_training_from_random_weights_warns_once(shared_data, tmp_path, timm_swin_t):
    from stereo.datasets import build_dataset
    from stereo.train import RandomStartWarning, TrainConfig, train
    from stereo.transforms import RandomCrop

    ds = build_dataset("sceneflow", shared_data / "SceneFlow")
    path = tmp_path / "swin_t.pth"
    torch.save(timm_swin_t.state_dict(), path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for args, expected in (({}, 1), ({"backbone_weights": str(path)}, 0)):
            config = TrainConfig(model="nmrf-swint", model_args=args, iters=1, batch_size=1, crop=(64, 128),
                                 workers=0, checkpoint_every=0, log_every=1, tensorboard=False)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                train(config, ds, tmp_path / f"run{expected}", transform=RandomCrop((64, 128)))
            starts = [w for w in caught if issubclass(w.category, RandomStartWarning)]
            assert len(starts) == expected, [str(w.message) for w in caught]
            if starts:
                assert "ImageNet Swin-T" in str(starts[0].message) and "backbone_weights" in str(starts[0].message)
    finally:
        torch.set_num_threads(threads)


def test_lightstereo_takes_the_same_option_name(tmp_path):
    trunk = _random_timm("mobilenetv2_100", seed=4)
    path = tmp_path / "mobilenetv2_100.pth"
    torch.save(trunk.state_dict(), path)
    model = create_model("lightstereo-s", backbone_weights=str(path))
    assert torch.equal(model.backbone.block2[0].conv_pw.weight, trunk.blocks[2][0].conv_pw.weight)
    assert model.random_init_warning is None
    assert "mobilenetv2_100" in create_model("lightstereo-s").random_init_warning
    with pytest.raises(ModelError, match="give the ImageNet backbone file once, as backbone_weights"):
        create_model("lightstereo-s", backbone_weights=str(path), pretrained_backbone=str(path))
