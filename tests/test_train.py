"""The trainer: it learns (overfit), it is deterministic, resumes bit-exactly, stops on NaN, refuses bad runs."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from stereo.errors import ModelError, TrainingError
from stereo.models import create_model, save_checkpoint
from stereo.train import StreamBatchSampler, TrainConfig, train

from train_toys import one_torch_thread, shift_and_gain, synthetic_dataset  # noqa: F401 (autouse fixture)

SMALL = dict(max_disp=32, stem=8, feat=16, width=16)


def tiny_config(**kw) -> TrainConfig:
    base = dict(model="corr2d-s", model_args=SMALL, iters=6, batch_size=2, crop=(32, 64), lr=1e-3,
                workers=0, log_every=1, checkpoint_every=3, seed=7)
    return TrainConfig(**{**base, **kw})


def states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def final_state(out_dir):
    return torch.load(out_dir / "final.pt", weights_only=True)


def test_defaults_are_the_papers_recipe():
    c = TrainConfig()
    assert (c.lr, c.weight_decay, c.eps, c.pct_start, c.clip_value) == (5e-4, 1e-5, 1e-8, 0.05, 0.1)
    assert (c.batch_size, c.crop, c.max_disp, c.amp) == (16, (352, 640), 192, None)


def test_tiny_network_overfits_a_few_samples(tmp_path):
    data = synthetic_dataset(4, 32, 64, 16)
    config = tiny_config(model_args={**SMALL, "max_disp": 16, "norm": "group"}, iters=300, crop=(32, 64), lr=4e-3,
                         log_every=1, checkpoint_every=0)
    result = train(config, data, tmp_path, transform=shift_and_gain)
    losses = [json.loads(line)["loss"] for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(losses) == 300 and result.iters == 300
    first, last = np.mean(losses[:3]), np.mean(losses[-10:])
    assert first / last >= 10, (first, last)
    assert result.final_loss == pytest.approx(losses[-1])


def test_same_seed_gives_identical_weights_and_another_seed_does_not(tmp_path):
    data = synthetic_dataset(3, 32, 64, 32)
    train(tiny_config(iters=3, checkpoint_every=0), data, tmp_path / "a", transform=shift_and_gain)
    train(tiny_config(iters=3, checkpoint_every=0, workers=2), data, tmp_path / "b", transform=shift_and_gain)
    train(tiny_config(iters=3, checkpoint_every=0, seed=8), data, tmp_path / "c", transform=shift_and_gain)
    a, b, c = (final_state(tmp_path / x)["model_state"] for x in "abc")
    assert states_equal(a, b)            # also independent of the number of loader workers
    assert not states_equal(a, c)


def test_resume_after_interruption_is_bit_identical(tmp_path):
    data = synthetic_dataset(3, 32, 64, 32)          # 3 samples, batch 2: epochs straddle batches
    full = train(tiny_config(), data, tmp_path / "full", transform=shift_and_gain)

    def interrupt(done, total, loss):
        if done == 4:                                  # one iteration past the checkpoint at 3
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        train(tiny_config(), data, tmp_path / "cut", progress=interrupt, transform=shift_and_gain)
    assert not (tmp_path / "cut" / "final.pt").exists()
    assert torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["iteration"] == 3
    resumed = train(tiny_config(workers=1), data, tmp_path / "cut", transform=shift_and_gain)

    a, b = final_state(tmp_path / "full"), final_state(tmp_path / "cut")
    assert states_equal(a["model_state"], b["model_state"])       # BatchNorm running stats included
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in ("exp_avg", "exp_avg_sq"))
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 6
    assert resumed.iters == full.iters == 6 and resumed.final_loss == full.final_loss
    log = [json.loads(line) for line in (tmp_path / "cut" / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log] == [1, 2, 3, 4, 5, 6]
    assert set(log[0]) >= {"iter", "loss", "lr", "it_s", "eta_s", "time"}
    again = train(tiny_config(), data, tmp_path / "cut", transform=shift_and_gain)   # complete: no more work
    assert again.iters == 6 and again.checkpoint == tmp_path / "cut" / "final.pt"


def test_stopping_at_a_fraction_and_continuing_later_gives_the_uninterrupted_weights(tmp_path):
    data = synthetic_dataset(3, 32, 64, 32)
    full = train(tiny_config(keep_at=(2,)), data, tmp_path / "full", transform=shift_and_gain)
    paused = train(tiny_config(stop_at=2, checkpoint_every=0), data, tmp_path / "cut", transform=shift_and_gain)
    assert paused.iters == 2 and paused.checkpoint == tmp_path / "cut" / "iter_2.pt"
    assert not (tmp_path / "cut" / "final.pt").exists()
    kept = torch.load(paused.checkpoint, weights_only=True)
    # the paused run is the full run at iteration 2 (OneCycle over all 6 iterations: same learning rate)
    assert states_equal(kept["model_state"], torch.load(tmp_path / "full" / "iter_2.pt",
                                                        weights_only=True)["model_state"])
    assert kept["scheduler"]["total_steps"] == 6 and kept["iteration"] == 2
    again = train(tiny_config(stop_at=2), data, tmp_path / "cut", transform=shift_and_gain)  # already there
    assert again.checkpoint == paused.checkpoint and again.iters == 2
    resumed = train(tiny_config(), data, tmp_path / "cut", transform=shift_and_gain)
    assert resumed.iters == 6 and resumed.final_loss == full.final_loss
    assert states_equal(final_state(tmp_path / "full")["model_state"], final_state(tmp_path / "cut")["model_state"])
    log = [json.loads(line) for line in (tmp_path / "cut" / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log] == [1, 2, 3, 4, 5, 6]


def test_segments_continued_in_process_equal_an_uninterrupted_run_and_a_chain_of_fresh_runs(tmp_path):
    """`pause` goes on from memory into the next segment's folder: the same weights as one run and as the chain
    of separate runs (each resuming the previous segment's kept checkpoint, as the orchestrator's segments do)."""
    import os
    data = synthetic_dataset(3, 32, 64, 32)
    full = train(tiny_config(), data, tmp_path / "full", transform=shift_and_gain)
    # the chain of fresh runs: segment folders s2, s4, then the model's own folder
    chain = [(tmp_path / "chain" / "s2", 2), (tmp_path / "chain" / "s4", 4), (tmp_path / "chain" / "end", None)]
    previous = None
    for folder, stop in chain:
        folder.mkdir(parents=True)
        if previous is not None:
            os.link(previous, folder / "last.pt")
        done = train(tiny_config(stop_at=stop, workers=1), data, folder, transform=shift_and_gain)
        previous = done.checkpoint
    # one process: pauses at 2 and 4 hand over to the next folder
    links = [(tmp_path / "one" / "s4", tiny_config(stop_at=4)), (tmp_path / "one" / "end", tiny_config(workers=1))]
    calls = []

    def pause(paused):
        calls.append((paused.iters, paused.checkpoint))
        return links.pop(0) if links else None
    one = train(tiny_config(stop_at=2), data, tmp_path / "one" / "s2", transform=shift_and_gain, pause=pause)
    assert calls == [(2, tmp_path / "one" / "s2" / "iter_2.pt"), (4, tmp_path / "one" / "s4" / "iter_4.pt")]
    assert one.iters == 6 and one.checkpoint == tmp_path / "one" / "end" / "final.pt"
    assert one.final_loss == full.final_loss
    a, b, c = final_state(tmp_path / "full"), torch.load(previous, weights_only=True), final_state(tmp_path / "one" / "end")
    for x in (b, c):
        assert states_equal(a["model_state"], x["model_state"])
        for sa, sx in zip(a["optimizer"]["state"].values(), x["optimizer"]["state"].values()):
            assert all(torch.equal(sa[k], sx[k]) for k in ("exp_avg", "exp_avg_sq"))
    for seg, stop in (("s2", 2), ("s4", 4)):        # each segment's kept checkpoint is the fresh chain's
        mine = torch.load(tmp_path / "one" / seg / f"iter_{stop}.pt", weights_only=True)
        theirs = torch.load(tmp_path / "chain" / seg / f"iter_{stop}.pt", weights_only=True)
        assert states_equal(mine["model_state"], theirs["model_state"]) and mine["iteration"] == stop
        assert mine["config"]["stop_at"] == theirs["config"]["stop_at"] == stop
    logs = {seg: [json.loads(line)["iter"] for line in (tmp_path / "one" / seg / "log.jsonl").read_text().splitlines()]
            for seg in ("s2", "s4", "end")}
    assert logs == {"s2": [1, 2], "s4": [3, 4], "end": [5, 6]}
    with pytest.raises(TrainingError, match="another recipe"):   # the next folder must be the same run's
        train(tiny_config(stop_at=2), data, tmp_path / "other", transform=shift_and_gain,
              pause=lambda paused: (tmp_path / "other2", tiny_config(lr=2e-3)))
    # a pause answered None stops there, as without a callback
    stopped = train(tiny_config(stop_at=2), data, tmp_path / "none", transform=shift_and_gain, pause=lambda paused: None)
    assert stopped.iters == 2 and stopped.checkpoint == tmp_path / "none" / "iter_2.pt"


def test_resuming_with_another_recipe_is_refused(tmp_path):
    data = synthetic_dataset(2, 32, 64, 32)
    train(tiny_config(iters=2), data, tmp_path, transform=shift_and_gain)
    with pytest.raises(TrainingError, match="different run.*lr"):
        train(tiny_config(iters=2, lr=5e-3), data, tmp_path, transform=shift_and_gain)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    data = synthetic_dataset(2, 16, 32, 16)
    config = tiny_config(model="train_toys:NanAfter", model_args={"nan_from": 5, "max_disp": 8},
                         iters=10, crop=(16, 32), checkpoint_every=2)
    with pytest.raises(TrainingError, match=r"non-finite loss.*iteration 5 of 10.*last\.pt"):
        train(config, data, tmp_path, transform=shift_and_gain)
    assert not (tmp_path / "final.pt").exists()
    kept = torch.load(tmp_path / "last.pt", weights_only=True)
    assert kept["iteration"] == 4
    assert all(torch.isfinite(v).all() for v in kept["model_state"].values() if v.is_floating_point())
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert log[-1]["iter"] == 5 and log[-1]["loss"] is None


def test_classical_and_mismatched_models_are_refused(tmp_path):
    data = synthetic_dataset(2, 32, 64, 32)
    with pytest.raises(TrainingError, match="no trainable parameters"):
        train(tiny_config(model="sgbm", model_args={}), data, tmp_path / "s", transform=shift_and_gain)
    with pytest.raises(TrainingError, match="amp='fp16' needs a CUDA device"):
        train(tiny_config(amp="fp16", device="cpu"), data, tmp_path / "a", transform=shift_and_gain)
    with pytest.raises(TrainingError, match="batch_size"):
        train(tiny_config(batch_size=0), data, tmp_path / "b", transform=shift_and_gain)
    other = create_model("corr2d-s", **{**SMALL, "feat": 24})
    save_checkpoint(tmp_path / "other.pt", other)
    with pytest.raises(ModelError, match="init checkpoint .*does not match"):
        train(tiny_config(init=str(tmp_path / "other.pt")), data, tmp_path / "i", transform=shift_and_gain)


def test_init_checkpoint_is_the_starting_point(tmp_path):
    data = synthetic_dataset(2, 32, 64, 32)
    torch.manual_seed(123)
    start = create_model("corr2d-s", **SMALL)
    save_checkpoint(tmp_path / "sf.pt", start)
    config = tiny_config(iters=1, lr=1e-12, init=str(tmp_path / "sf.pt"), checkpoint_every=0)
    train(config, data, tmp_path / "ft", transform=shift_and_gain)
    tuned = final_state(tmp_path / "ft")["model_state"]
    for k, v in start.state_dict().items():
        if v.is_floating_point() and "running" not in k:
            assert torch.allclose(tuned[k], v, atol=1e-6), k


def test_stream_covers_each_epoch_once_and_splits_over_ranks():
    data = synthetic_dataset(5, 8, 8, 8)
    single = StreamBatchSampler(data, seed=3, global_batch=4, start=0, stop=5)
    keys = [k for batch in single for k in batch]
    indices = [i for i, _ in keys]
    assert sorted(indices[:5]) == [0, 1, 2, 3, 4] and sorted(indices[5:10]) == [0, 1, 2, 3, 4]
    assert indices[:5] == list(data.epoch_order(3, 0))
    assert len({s for _, s in keys}) == len(keys)                  # a fresh augmentation seed per position
    ranks = [list(StreamBatchSampler(data, 3, 4, 0, 5, rank=r, world=2)) for r in (0, 1)]
    assert [a + b for a, b in zip(*ranks)] == list(single)
    resumed = list(StreamBatchSampler(data, 3, 4, start=2, stop=5))
    assert resumed == list(single)[2:]


def test_default_augmentation_is_the_papers_and_independent_of_workers(tmp_path):
    data = synthetic_dataset(3, 48, 80, 32)                  # larger than the crop: random crop positions
    config = tiny_config(iters=2, checkpoint_every=0, crop=(32, 64))
    train(config, data, tmp_path / "w0")                    # build_train_transform(crop=config.crop)
    train(tiny_config(iters=2, checkpoint_every=0, crop=(32, 64), workers=2), data, tmp_path / "w2")
    train(tiny_config(iters=2, checkpoint_every=0, crop=(32, 64), augment={"jitter": False, "erase_prob": 0.0}),
          data, tmp_path / "plain")
    a, b, c = (final_state(tmp_path / x)["model_state"] for x in ("w0", "w2", "plain"))
    assert states_equal(a, b) and not states_equal(a, c)
    with pytest.raises(TrainingError, match="bad augmentation options"):
        train(tiny_config(augment={"no_such_option": 1}), data, tmp_path / "bad")


def test_tensorboard_without_the_package_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "torch.utils.tensorboard", None)   # import fails
    with pytest.raises(TrainingError, match="needs the tensorboard package"):
        train(tiny_config(iters=1, tensorboard=True), synthetic_dataset(2, 32, 64, 32), tmp_path,
              transform=shift_and_gain)
