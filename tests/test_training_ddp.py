"""DDP (gloo, 2 CPU processes): parameters after a few steps equal a single-process run on the
same triplets (tolerance 1e-5 absolute)."""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from mrnetvlad.training.trainer import Trainer

sys.path.insert(0, str(Path(__file__).parent))
from test_training_utils import make_tiny_set, tiny_model, tiny_train_config  # noqa: E402


def _train(ds, out, dist=(0, 1)):
    from mrnetvlad.pipelines.train import prepare_prefix

    conf = tiny_train_config(epochs=1, batch_queries=4, cache_refresh=100, lr=0.01)
    model = tiny_model(seed=3)
    prefix = prepare_prefix(conf, model, [ds], progress=False)
    trainer = Trainer(conf, model, ds, out, prefix=prefix, dist=dist, progress=False)
    trainer.fit()
    return trainer


def _worker(rank, world, port, ds, out):
    sys.path.insert(0, str(Path(__file__).parent))
    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        trainer = _train(ds, out, (rank, world))
        if rank == 0:
            torch.save({k: v.detach().clone() for k, v in trainer.model.named_parameters()}, Path(out) / "params.pt")
            torch.save({"steps": trainer.global_step}, Path(out) / "steps.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_equals_single_process(tmp_path):
    ds = make_tiny_set(tmp_path / "img", n=8)
    mp.spawn(_worker, args=(2, _free_port(), ds, tmp_path / "ddp"), nprocs=2, join=True)
    single = _train(ds, tmp_path / "single")
    ddp_params = torch.load(tmp_path / "ddp" / "params.pt", weights_only=True)
    assert torch.load(tmp_path / "ddp" / "steps.pt", weights_only=True)["steps"] == single.global_step >= 2
    start = dict(tiny_model(seed=3).named_parameters())
    for name, p in single.model.named_parameters():
        assert torch.allclose(ddp_params[name], p.detach(), atol=1e-5), name
    assert (single.model.pool.centroids - start["pool.centroids"]).abs().max() > 1e-6
    assert (tmp_path / "ddp" / "last.pth").is_file()
