"""DDP (torchrun environment, gloo on CPU): two processes each taking half of the global batch end with the
same weights as one process taking all of it."""
from __future__ import annotations

import importlib.util
import os
import socket

import torch
import torch.multiprocessing as mp

from stereo.train import TrainConfig, train

from train_toys import one_torch_thread, shift_and_gain, synthetic_dataset  # noqa: F401 (autouse fixture)


def config() -> TrainConfig:
    # GroupNorm: batch statistics must not depend on how the batch is split over ranks
    return TrainConfig(model="corr2d-s", model_args=dict(max_disp=16, stem=8, feat=16, width=8, norm="group"),
                       iters=3, batch_size=4, crop=(32, 64), lr=1e-3, workers=0, log_every=1, checkpoint_every=2,
                       seed=11)


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    train(config(), synthetic_dataset(4, 32, 64, 16), out_dir, transform=shift_and_gain)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_ranks_match_one_process(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path / "ddp")), nprocs=2, join=True)
    single = train(config(), synthetic_dataset(4, 32, 64, 16), tmp_path / "one", transform=shift_and_gain)
    a = torch.load(tmp_path / "ddp" / "final.pt", weights_only=True)
    b = torch.load(single.checkpoint, weights_only=True)
    assert a["iteration"] == b["iteration"] == 3
    assert len(a["rng"]) == 2                         # every rank's RNG state is kept for an exact resume
    for k, v in b["model_state"].items():
        assert torch.allclose(a["model_state"][k], v, rtol=1e-4, atol=1e-6), k
    assert abs(a["loss"] - b["loss"]) < 1e-5 * max(1.0, abs(b["loss"]))
    assert (tmp_path / "ddp" / "log.jsonl").is_file()
    # TensorBoard scalars (on by default where it is installed) come from rank 0 alone: one event file
    events = sorted((tmp_path / "ddp" / "tb").glob("**/events.out.tfevents.*"))
    assert len(events) == (1 if importlib.util.find_spec("tensorboard") else 0), events
