"""DDP on CPU: two gloo processes train one tiny policy; gradients are averaged, so weights agree."""

import hashlib
import os
import socket

import torch
import torch.multiprocessing as mp

from ropotter_core.policy.model import PolicyConfig
from ropotter_core.policy.synthetic import write_synthetic_dataset
from ropotter_core.policy.train import LATEST, POLICY, TrainConfig, train


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
    )
    torch.set_num_threads(1)
    try:
        res = train(
            data,
            "dp3",
            out,
            PolicyConfig(encoder="dp3", down_dims=(16, 32)),
            TrainConfig(batch_size=8, steps=6, lr=1e-3, warmup_steps=2),
            progress=False,
        )
        h = hashlib.sha256(
            b"".join(p.detach().numpy().tobytes() for p in res.core.net.parameters())
        ).hexdigest()
        with open(os.path.join(out, f"rank{rank}.sha"), "w") as f:
            f.write(f"{h} {res.steps} {res.extra['world_size']}")
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def test_two_process_gloo_training_keeps_ranks_in_sync(tmp_path):
    data = write_synthetic_dataset(tmp_path / "syn.zarr", n_episodes=2, ticks_per_episode=40)  # 10 samples
    out = tmp_path / "run"
    out.mkdir()
    mp.spawn(_worker, args=(2, _free_port(), str(data), str(out)), nprocs=2, join=True)
    h0, h1 = ((out / f"rank{r}.sha").read_text().split() for r in (0, 1))
    assert h0 == h1  # identical parameters after 6 synchronised steps
    assert h0[1:] == ["6", "2"]
    assert (out / LATEST).is_file() and (out / POLICY).is_file()  # rank 0 wrote
