"""Process-group setup for ``torchrun`` (single node or multi-node rendezvous) and small collectives.

``torchrun`` exports ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT`` (after its rendezvous, also across nodes); :meth:`DistributedContext.from_env`
reads them and initializes the default process group with ``env://``: NCCL when
training on CUDA, gloo on CPU. Without those variables it is a world of one and
every collective is a no-op, so the trainer has a single code path.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from torch import Tensor

from omg_core.errors import ConfigError

__all__ = ["DistributedContext", "resolve_device"]

_TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> ``cuda:LOCAL_RANK`` when CUDA is available, else ``cpu``; ``cuda`` -> ``cuda:LOCAL_RANK``."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("device 'cuda' requested but CUDA is not available (use --set device=cpu)")
        return torch.device("cuda", local_rank % max(1, torch.cuda.device_count()))
    from omg_core.devices import parse_device

    return parse_device(name)


def _env_int(name: str) -> int:
    value = os.environ[name]
    try:
        return int(value)
    except ValueError as exc:
        raise ConfigError(f"environment variable {name}={value!r} is not an integer (set by torchrun)") from exc


@dataclass
class DistributedContext:
    """Rank, world size and device of this process, and whether it owns the process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    backend: str | None = None
    owns_group: bool = False

    @classmethod
    def from_env(cls, device: str = "auto", *, timeout_s: float = 1800.0) -> DistributedContext:
        """Join the process group torchrun set up (a world of one when not launched by torchrun)."""
        single = "WORLD_SIZE" not in os.environ or _env_int("WORLD_SIZE") == 1
        if single and not dist.is_initialized():
            local_rank = _env_int("LOCAL_RANK") if "LOCAL_RANK" in os.environ else 0
            return cls(device=resolve_device(device, local_rank), local_rank=local_rank)
        missing = [name for name in _TORCHRUN_VARS if name not in os.environ]
        if missing:
            raise ConfigError(f"distributed launch is missing environment variables {missing} (use torchrun)")
        rank, world, local_rank = _env_int("RANK"), _env_int("WORLD_SIZE"), _env_int("LOCAL_RANK")
        resolved = resolve_device(device, local_rank)
        backend = "nccl" if resolved.type == "cuda" else "gloo"
        owns = False
        if not dist.is_initialized():
            if resolved.type == "cuda":
                torch.cuda.set_device(resolved)
            dist.init_process_group(
                backend=backend,
                init_method="env://",
                rank=rank,
                world_size=world,
                timeout=datetime.timedelta(seconds=timeout_s),
            )
            owns = True
        else:
            backend = dist.get_backend()
        return cls(rank=rank, world_size=world, local_rank=local_rank, device=resolved, backend=backend, owns_group=owns)

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def _collective_device(self) -> torch.device:
        # NCCL moves CUDA tensors only; gloo works on CPU tensors.
        return self.device if self.backend == "nccl" else torch.device("cpu")

    def barrier(self) -> None:
        if self.is_distributed:
            if self.backend == "nccl":
                dist.barrier(device_ids=[self.device.index or 0])
            else:
                dist.barrier()

    def all_reduce_sum(self, values: Tensor) -> Tensor:
        """Element-wise sum over ranks (a float64 copy on the collective's device, returned on CPU)."""
        out = values.detach().to(self._collective_device(), torch.float64).clone()
        if self.is_distributed:
            dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out.cpu()

    def all_reduce_max(self, values: Tensor) -> Tensor:
        out = values.detach().to(self._collective_device(), torch.float64).clone()
        if self.is_distributed:
            dist.all_reduce(out, op=dist.ReduceOp.MAX)
        return out.cpu()

    def gather_bytes(self, payload: bytes) -> list[bytes] | None:
        """Every rank's ``payload`` on rank 0 (None elsewhere), through tensor collectives (no pickling)."""
        if not self.is_distributed:
            return [payload]
        device = self._collective_device()
        length = torch.tensor([len(payload)], dtype=torch.int64, device=device)
        lengths = [torch.zeros_like(length) for _ in range(self.world_size)]
        dist.all_gather(lengths, length)
        longest = int(max(int(item.item()) for item in lengths))
        buffer = torch.zeros(longest, dtype=torch.uint8, device=device)
        if payload:
            buffer[: len(payload)] = torch.frombuffer(bytearray(payload), dtype=torch.uint8).to(device)
        buffers = [torch.zeros_like(buffer) for _ in range(self.world_size)]
        dist.all_gather(buffers, buffer)  # all_gather: gloo has no gather for every dtype
        if not self.is_main:
            return None
        return [bytes(buf[: int(size.item())].cpu().numpy().tobytes()) for buf, size in zip(buffers, lengths)]

    def close(self) -> None:
        if self.owns_group and dist.is_initialized():
            dist.destroy_process_group()
            self.owns_group = False
