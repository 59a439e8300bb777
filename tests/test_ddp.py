"""DDP (gloo, 2 CPU processes) with batch B per rank == one process with batch 2B."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from helpers import small_config, synth_root

from diffssc.checkpoint import latest_checkpoint, load_checkpoint
from diffssc.train import TrainOptions, train


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(rank: int, world: int, port: int, net: str, cfg_json: str, root: str, out: str) -> None:
    from diffssc.config import Config

    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    try:
        train(net, Config.from_json(cfg_json), root, out, TrainOptions(progress=False))
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


@pytest.fixture(scope="session")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_root(tmp_path_factory.getbasetemp())


@pytest.mark.slow
@pytest.mark.parametrize("net", ["diffusion"])
def test_ddp_two_ranks_equal_single_process(net: str, data_root: Path, tmp_path: Path) -> None:
    steps = 3
    cfg_ddp = small_config(net, steps=steps, batch=1)
    cfg_one = small_config(net, steps=steps, batch=2)
    mp.spawn(_worker, args=(2, _free_port(), net, cfg_ddp.to_json(), str(data_root), str(tmp_path / "ddp")), nprocs=2, join=True)
    train(net, cfg_one, data_root, tmp_path / "one", TrainOptions(progress=False))
    a = load_checkpoint(latest_checkpoint(tmp_path / "ddp")).weights
    b = load_checkpoint(latest_checkpoint(tmp_path / "one")).weights
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)
