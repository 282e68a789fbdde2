"""TrainConfig files and overrides, the LR schedule, EMA, and the checkpoint state format."""

from __future__ import annotations

import itertools
import json
import math
import random

import numpy as np
import pytest
import torch

from omg_core.errors import CheckpointError, ConfigError
from omg_core.train.checkpointing import (
    capture_rng_state,
    optimizer_state_from_flat,
    optimizer_state_to_flat,
    restore_rng_state,
)
from omg_core.train.config import LRScheduleConfig, TrainConfig, parse_override
from omg_core.train.ema import EMA
from omg_core.train.schedule import WarmupCosineSchedule

# --------------------------------------------------------------------------- config


def test_defaults_are_the_papers_hyperparameters():
    config = TrainConfig()
    assert config.optimizer.lr == 6e-5
    assert config.optimizer.weight_decay == 0.01
    assert config.optimizer.grad_clip == 1.0
    assert config.lr_schedule.warmup_steps == 2000
    assert config.lr_schedule.min_lr == 1e-6
    assert config.lr_schedule.decay == "cosine"
    assert config.precision == "auto"  # the paper's bf16 where the device multiplies bf16 natively (below)
    assert config.steps == 100_000
    assert config.batch_size == 128
    assert config.global_batch_size(8) == 1024  # paper: 8 GPUs x 128


@pytest.mark.parametrize("suffix", [".yaml", ".json", ".toml"])
def test_config_files_in_every_format_load_the_same(tmp_path, suffix):
    text = {
        ".yaml": "preset: tiny\nsteps: 50\nmodalities:\n  text: {dropout: 0.2}\noptimizer:\n  lr: 1.0e-4\n",
        ".json": json.dumps({"preset": "tiny", "steps": 50, "modalities": {"text": {"dropout": 0.2}},
                             "optimizer": {"lr": 1e-4}}),
        ".toml": 'preset = "tiny"\nsteps = 50\n[modalities.text]\ndropout = 0.2\n[optimizer]\nlr = 1e-4\n',
    }[suffix]
    path = tmp_path / f"run{suffix}"
    path.write_text(text)
    config = TrainConfig.load(path)
    assert (config.preset, config.steps, config.optimizer.lr) == ("tiny", 50, 1e-4)
    assert config.modalities == {"text": {"dropout": 0.2}}
    assert config.modality_config_dicts() == [{"dropout": 0.2, "kind": "text"}]


def test_overrides_apply_after_the_file_and_parse_json_values(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("preset: tiny\noptimizer: {lr: 1.0e-4}\n")
    config = TrainConfig.load(
        path,
        overrides={"steps": 7},
        sets=["optimizer.lr=3e-4", "optimizer.betas=[0.9, 0.95]", "ema.enabled=true", "data.path=/data/g1",
              "modalities.text.encoder=/models/t5"],
    )
    assert config.steps == 7
    assert config.optimizer.lr == 3e-4 and config.optimizer.betas == (0.9, 0.95)
    assert config.ema.enabled is True
    assert config.data.path == "/data/g1"
    assert config.modalities == {"text": {"encoder": "/models/t5"}}
    assert parse_override("seed=12") == ("seed", 12)
    assert parse_override("device=cuda:1") == ("device", "cuda:1")


def test_modalities_accept_a_list_or_comma_string():
    assert TrainConfig(modalities="text, audio").modalities == {"text": {}, "audio": {}}
    assert TrainConfig(modalities=["human_ref"]).modalities == {"human_ref": {}}


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["stepz=3"], r"stepz: Extra inputs are not permitted"),
        (["optimizer.lr=-1"], r"optimizer\.lr: Input should be greater than 0"),
        (["preset=XXL"], r"unknown preset 'XXL'"),
        (["batch_size=0"], r"batch_size: Input should be greater than or equal to 1"),
        (["optimizer.betas=[0.9, 1.5]"], r"betas must lie in \[0, 1\)"),
        (["device=tpu"], r"device must be auto, cpu, cuda"),
        (["backbone_overrides.num_heads=5"], r"divisible by num_heads"),
        (["modalities.text.kind=audio"], r"modalities\.text\.kind"),
    ],
)
def test_invalid_configs_raise_config_errors_naming_the_field(sets, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig.load(None, sets=sets)


def test_bad_override_syntax_and_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_override("steps")
    with pytest.raises(ConfigError, match="cannot read config file"):
        TrainConfig.load(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: [1,\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML"):
        TrainConfig.load(bad)
    listing = tmp_path / "list.json"
    listing.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="must be a mapping"):
        TrainConfig.load(listing)
    other = tmp_path / "run.ini"
    other.write_text("x")
    with pytest.raises(ConfigError, match="unknown config format"):
        TrainConfig.load(other)


def test_finetune_section_restricts_modalities_to_the_finetuned_one():
    TrainConfig(finetune={"base": "runs/a", "modality": "pico"}, modalities={"pico": {"dropout": 0.2}})
    with pytest.raises(ValueError, match="modalities of the base model"):
        TrainConfig(finetune={"base": "runs/a", "modality": "pico"}, modalities={"text": {}})


# --------------------------------------------------------------------------- LR schedule


def test_schedule_warms_up_linearly_then_decays_by_cosine_to_the_floor():
    schedule = WarmupCosineSchedule(6e-5, 100_000, LRScheduleConfig(warmup_steps=2000, min_lr=1e-6))
    assert schedule.lr_at(0) == pytest.approx(6e-5 / 2000)
    assert schedule.lr_at(999) == pytest.approx(6e-5 * 1000 / 2000)
    assert schedule.lr_at(1999) == pytest.approx(6e-5)
    assert schedule.lr_at(2000) == pytest.approx(6e-5)
    midpoint = 2000 + (100_000 - 1 - 2000) / 2
    assert schedule.lr_at(int(midpoint)) == pytest.approx((6e-5 + 1e-6) / 2, rel=1e-4)
    assert schedule.lr_at(99_999) == pytest.approx(1e-6)
    assert schedule.lr_at(150_000) == pytest.approx(1e-6)  # past the end: the floor
    values = [schedule.lr_at(step) for step in range(2000, 100_000, 997)]
    assert all(a >= b for a, b in itertools.pairwise(values))  # monotone decay
    # the cosine shape at a quarter of the decay
    quarter = 2000 + (100_000 - 1 - 2000) / 4
    expected = 1e-6 + (6e-5 - 1e-6) * 0.5 * (1 + math.cos(math.pi / 4))
    assert schedule.lr_at(round(quarter)) == pytest.approx(expected, rel=1e-4)


def test_schedule_sets_optimizer_groups_and_supports_constant_and_no_warmup():
    param = torch.nn.Parameter(torch.zeros(2))
    optimizer = torch.optim.AdamW([{"params": [param]}, {"params": [], "lr_scale": 0.5}], lr=1.0)
    schedule = WarmupCosineSchedule(1e-3, 10, LRScheduleConfig(warmup_steps=0, decay="constant"))
    assert schedule.apply(optimizer, 0) == 1e-3
    assert [group["lr"] for group in optimizer.param_groups] == [1e-3, 5e-4]
    cosine = WarmupCosineSchedule(1e-3, 10, LRScheduleConfig(warmup_steps=0, min_lr=0.0))
    assert cosine.lr_at(0) == pytest.approx(1e-3) and cosine.lr_at(9) == pytest.approx(0.0)
    with pytest.raises(ConfigError, match="exceeds the peak"):
        WarmupCosineSchedule(1e-6, 10, LRScheduleConfig(min_lr=1e-3))
    assert cosine.check_state(cosine.state_dict()) == []
    assert cosine.check_state({**cosine.state_dict(), "total_steps": 20}) == ["total_steps: 20 -> 10"]


# --------------------------------------------------------------------------- EMA


def test_ema_averages_trainable_weights_with_warmup_and_swaps_them_in():
    model = torch.nn.Linear(3, 2)
    model.bias.requires_grad_(False)
    ema = EMA(model, decay=0.5, warmup=False)
    assert set(ema.shadow) == {"weight"}  # frozen parameters are not tracked
    start = model.weight.detach().clone()
    with torch.no_grad():
        model.weight.add_(2.0)
    ema.update()
    assert torch.allclose(ema.shadow["weight"], start + 1.0)  # 0.5 * start + 0.5 * (start + 2)
    with ema.applied(model):
        assert torch.allclose(model.weight, start + 1.0)
    assert torch.allclose(model.weight, start + 2.0)  # restored
    warm = EMA(model, decay=0.9999)
    assert warm.current_decay() == pytest.approx(0.1)  # (1 + 0) / (10 + 0)
    with pytest.raises(CheckpointError, match="does not match"):
        warm.load_state({"bias": torch.zeros(2)}, 1)


# --------------------------------------------------------------------------- checkpoint state


def test_optimizer_state_round_trips_without_pickle():
    model = torch.nn.Sequential(torch.nn.Linear(4, 4), torch.nn.LayerNorm(4))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.8, 0.95))
    for _ in range(3):
        model(torch.randn(5, 4)).square().sum().backward()
        optimizer.step()
    tensors, meta = optimizer_state_to_flat(optimizer.state_dict())
    json.dumps(meta)  # the non-tensor part is plain JSON
    restored = torch.optim.AdamW(model.parameters(), lr=1.0)
    restored.load_state_dict(optimizer_state_from_flat(tensors, json.loads(json.dumps(meta))))
    assert restored.param_groups[0]["betas"] == (0.8, 0.95)
    for key, value in optimizer.state_dict()["state"].items():
        for name, tensor in value.items():
            assert torch.equal(restored.state_dict()["state"][key][name], tensor)


def test_rng_states_round_trip_through_json():
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    state = json.loads(json.dumps(capture_rng_state()))
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    random.seed(9)
    np.random.seed(9)
    torch.manual_seed(9)
    restore_rng_state(state)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected
    with pytest.raises(CheckpointError, match="malformed"):
        restore_rng_state({"python": {}})


# --------------------------------------------------------------------------- distributed context


def test_without_torchrun_the_context_is_a_world_of_one(monkeypatch):
    from omg_core.train.distributed import DistributedContext, resolve_device

    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    ctx = DistributedContext.from_env("cpu")
    assert (ctx.rank, ctx.world_size, ctx.is_main, ctx.is_distributed) == (0, 1, True, False)
    assert ctx.device == torch.device("cpu") and ctx.backend is None
    values = torch.tensor([1.5, 2.0])
    assert torch.equal(ctx.all_reduce_sum(values), values.double())
    assert ctx.gather_bytes(b"abc") == [b"abc"]
    ctx.barrier()
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(ConfigError, match="not an integer"):
        monkeypatch.setenv("WORLD_SIZE", "two")
        DistributedContext.from_env("cpu")


def test_auto_precision_is_bf16_only_where_bf16_is_fast(monkeypatch):
    import torch

    import omg_core.devices
    from omg_core.train.precision import resolve_precision

    cpu = torch.device("cpu")
    assert resolve_precision("bf16", cpu) == "bf16" and resolve_precision("fp32", cpu) == "fp32"
    monkeypatch.setattr(omg_core.devices, "cpu_has_fast_bf16", lambda: True)
    assert resolve_precision("auto", cpu) == "bf16"
    monkeypatch.setattr(omg_core.devices, "cpu_has_fast_bf16", lambda: False)
    assert resolve_precision("auto", cpu) == "fp32"


def test_cpu_bf16_detection_reads_the_cpu_flags(monkeypatch, tmp_path):
    import builtins

    from omg_core.devices import cpu_has_fast_bf16

    real_open = builtins.open
    for flags, expected in (("fpu avx2 fma", False), ("fpu avx512f avx512_bf16", True), ("fp asimd bf16", True)):
        fake = tmp_path / "cpuinfo"
        fake.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
        monkeypatch.setattr(builtins, "open", lambda path, *a, _f=fake, **k: real_open(_f if path == "/proc/cpuinfo" else path, *a, **k))
        assert cpu_has_fast_bf16() is expected, flags
        monkeypatch.setattr(builtins, "open", real_open)
