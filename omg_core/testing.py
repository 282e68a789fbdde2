"""Helpers for plugin authors' tests: the modality contract check and in-process registration.

Typical plugin test::

    from omg_core.testing import check_modality, registered_modality

    def test_contract():
        check_modality(MySpec())

    def test_pipeline_sees_it():
        with registered_modality(MySpec()):
            assert "mine" in omg_core.plugins.list_modalities()

``import omg_core.testing`` is cheap: torch and the plugin machinery are
imported only when a helper runs.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import Tensor, nn

    from omg_core.conditioning import Condition, ContextTokens, FrameModulation
    from omg_core.plugins.manager import PluginInfo
    from omg_core.plugins.spec import ModalityConfig, ModalitySpec, MotionWindow

__all__ = ["check_modality", "example_motion_window", "registered_modality", "registered_plugin", "throwaway_venv"]

# Seed of the parameter perturbation and the fresh rebuild used by the state_dict round trip.
_PERTURB_SEED = 1234
_REBUILD_SEED = 4321


class _Checker:
    """One run of the contract; every failure is an AssertionError starting with the spec's name."""

    def __init__(self, spec: ModalitySpec) -> None:
        self.spec = spec
        self.label = f"check_modality({getattr(spec, 'name', type(spec).__name__)!r})"

    def fail(self, message: str) -> None:
        raise AssertionError(f"{self.label}: {message}")

    def expect(self, condition: bool, message: str) -> None:
        if not condition:
            self.fail(message)

    def call(self, what: str, function: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return function(*args, **kwargs)
        except AssertionError:
            raise
        except Exception as exc:
            raise AssertionError(f"{self.label}: {what} raised {type(exc).__name__}: {exc}") from exc


def _shape(tensor: Tensor) -> list[int]:
    return list(tensor.shape)


def check_modality(
    spec: ModalitySpec,
    *,
    config: ModalityConfig | None = None,
    hidden_dim: int = 32,
    num_layers: int = 2,
    horizon: int = 60,
    batch_size: int = 2,
    fps: float = 30.0,
) -> None:
    """Run the ModalitySpec contract against ``spec``; raise AssertionError with a precise message on the first breach.

    Checks, in order: the static spec validation; the config's JSON round
    trip and ``extra="forbid"``; ``preprocess(example_input())`` gives a
    deterministic batch-of-1 Condition of the right dims with a bool mask;
    ``collate`` batches it (also together with a null condition); encoder and
    adapter build and produce the interface's type and shapes (frame:
    FrameModulation params ``[B,num_layers,H,k*hidden_dim]``; context:
    ContextTokens ``[B,N,hidden_dim]``); a fresh frame adapter emits exactly
    zero params and a context gate is None or finite; ``null_condition`` has an
    all-False mask and, like ``drop(condition, keep=False)``, masks every
    output frame / token; every trainable parameter gets a gradient; and a
    ``safetensors`` save/load of the modules into a fresh build reproduces
    the outputs exactly. Global RNG state is left untouched.
    """
    import torch

    checker = _Checker(spec)
    with torch.random.fork_rng(devices=[]):
        _run_checks(checker, spec, config, hidden_dim, num_layers, horizon, batch_size, fps)


def _run_checks(
    checker: _Checker,
    spec: ModalitySpec,
    config: ModalityConfig | None,
    hidden_dim: int,
    num_layers: int,
    horizon: int,
    batch_size: int,
    fps: float,
) -> None:
    import torch
    from pydantic import ValidationError
    from torch import nn

    from omg_core.errors import PluginError
    from omg_core.conditioning import Condition, drop
    from omg_core.plugins.spec import validate_modality_spec

    try:
        validate_modality_spec(spec)
    except PluginError as exc:
        checker.fail(f"invalid spec: {exc}")
    config_class = spec.config_class

    # -- config
    if config is None:
        config = spec.default_config()
    checker.expect(
        isinstance(config, config_class),
        f"config must be a {config_class.__name__}, got {type(config).__name__}",
    )
    dumped = checker.call("config.model_dump_json()", config.model_dump_json)
    restored = checker.call(f"{config_class.__name__}.model_validate_json()", config_class.model_validate_json, dumped)
    checker.expect(restored == config, f"config does not round-trip through JSON: {dumped} -> {restored!r}")
    try:
        config_class.model_validate({**config.model_dump(), "__unknown_field__": 1})
    except ValidationError:
        pass
    else:
        checker.fail(f"{config_class.__name__} accepted an unknown field; keep model_config extra='forbid'")
    input_dim = spec.input_dim(config)

    # -- preprocess
    raw = checker.call("example_input()", spec.example_input, config, horizon, fps)
    condition = checker.call("preprocess(example_input())", spec.preprocess, raw, config, horizon=horizon, fps=fps)
    _check_condition(checker, spec, condition, "preprocess()", batch=1, horizon=horizon, input_dim=input_dim)
    checker.expect(
        bool(condition.mask.any()),
        "preprocess(example_input()) gave an all-False mask; the example must be valid input",
    )
    again = checker.call("preprocess() (second call)", spec.preprocess, raw, config, horizon=horizon, fps=fps)
    checker.expect(
        torch.equal(again.value, condition.value) and torch.equal(again.mask, condition.mask),
        "preprocess() is not deterministic: two calls on the same input differ",
    )

    # -- collate
    batch = checker.call("collate()", spec.collate, [condition] * batch_size)
    _check_condition(
        checker, spec, batch, f"collate() of {batch_size}", batch=batch_size, horizon=horizon, input_dim=input_dim
    )
    null = checker.call("null_condition()", spec.null_condition, config, batch_size, horizon)
    _check_condition(checker, spec, null, "null_condition()", batch=batch_size, horizon=horizon, input_dim=input_dim)
    checker.expect(
        not bool(null.mask.any()), f"null_condition() mask must be all False, got {int(null.mask.sum())} True entries"
    )
    null_one = checker.call("null_condition(batch_size=1)", spec.null_condition, config, 1, horizon)
    mixed = checker.call("collate([condition, null_condition(1)])", spec.collate, [condition, null_one])
    checker.expect(mixed.batch_size == 2, f"collate([condition, null]) gave batch {mixed.batch_size}, expected 2")

    # -- modules
    encoder = checker.call("build_encoder()", spec.build_encoder, config, hidden_dim)
    adapter = checker.call("build_adapter()", spec.build_adapter, config, hidden_dim, num_layers)
    checker.expect(
        isinstance(encoder, nn.Module), f"build_encoder() must return an nn.Module, got {type(encoder).__name__}"
    )
    checker.expect(
        isinstance(adapter, nn.Module), f"build_adapter() must return an nn.Module, got {type(adapter).__name__}"
    )
    module = checker.call("build_module()", spec.build_module, config, hidden_dim, num_layers).eval()

    with torch.no_grad():
        output = _check_output(checker, spec, module, batch, "the collated example", hidden_dim, num_layers, horizon)
        if spec.interface == "frame":
            params = output.params
            nonzero = int(torch.count_nonzero(params))
            checker.expect(
                nonzero == 0,
                f"a freshly built frame adapter must emit exactly zero params (identity); got {nonzero} non-zero "
                f"values, max |param| = {float(params.abs().max()):.3g}. Zero-initialize its last layer "
                "(omg_core.model.adapters.zero_module)",
            )
        elif output.gate is not None:
            checker.expect(bool(torch.isfinite(output.gate)), f"context gate must be finite, got {float(output.gate):.6g}")

        for what, absent in (
            ("null_condition()", null),
            ("drop(condition, keep=False)", drop(batch, torch.zeros(batch_size, dtype=torch.bool))),
        ):
            absent_output = _check_output(checker, spec, module, absent, what, hidden_dim, num_layers, horizon)
            checker.expect(
                not bool(absent_output.mask.any()),
                f"{what} must reach the backbone fully masked (no effect), but its output mask has "
                f"{int(absent_output.mask.sum())} True entries",
            )

    # -- derived from the motion (optional hook)
    from omg_core.plugins.spec import derives_from_motion, validate_derived_condition

    if derives_from_motion(spec):
        window = example_motion_window(batch_size, horizon=horizon, fps=fps)
        derived = checker.call("from_motion(example_motion_window())", spec.from_motion, window, config)
        checker.expect(derived is not None, "from_motion() returned None for a walking, turning example window")
        try:
            validate_derived_condition(spec, config, derived, batch_size=batch_size, horizon=horizon)
        except PluginError as exc:
            checker.fail(str(exc))
        again = checker.call("from_motion() (second call)", spec.from_motion, window, config)
        checker.expect(
            torch.equal(again.value, derived.value) and torch.equal(again.mask, derived.mask),
            "from_motion() is not deterministic: two calls on the same window differ",
        )
        checker.expect(bool(derived.mask.any()), "from_motion() gave an all-False mask on the example window")
        one = Condition(derived.value[:1], derived.mask[:1], None if derived.extra is None else {
            key: tensor[:1] for key, tensor in derived.extra.items()
        })
        mixed = checker.call("collate([from_motion()[:1], null_condition(1)])", spec.collate, [one, null_one])
        checker.expect(mixed.batch_size == 2, f"collate([derived, null]) gave batch {mixed.batch_size}, expected 2")
        with torch.no_grad():
            _check_output(checker, spec, module, derived, "from_motion()", hidden_dim, num_layers, horizon)

    # -- gradients reach every trainable parameter (also what DDP needs)
    _perturb(module)
    trainable = [(name, p) for name, p in module.named_parameters() if p.requires_grad]
    checker.expect(bool(trainable), "encoder + adapter have no trainable parameters")
    module.zero_grad(set_to_none=True)
    output = module(batch)
    values = output.params if spec.interface == "frame" else output.tokens
    checker.expect(
        bool(values.abs().sum() > 0),
        "with perturbed weights the module still outputs all zeros: it ignores its weights",
    )
    loss = values.square().sum()
    if spec.interface == "context" and output.gate is not None:
        loss = loss + output.gate  # the gate scales the backbone's gated attention, not the tokens
    loss.backward()
    missing = [name for name, p in trainable if p.grad is None]
    checker.expect(not missing, f"trainable parameters receive no gradient (unused?): {missing}")

    # -- safetensors round trip into a fresh build
    from safetensors.torch import load_model, save_model

    with torch.no_grad():
        reference = module(batch)
    with tempfile.TemporaryDirectory(prefix="omg-check-") as directory:
        path = os.path.join(directory, f"{spec.name}.safetensors")
        checker.call("safetensors save_model()", save_model, module, path)
        torch.manual_seed(_REBUILD_SEED)
        fresh = checker.call("build_module() (rebuild)", spec.build_module, config, hidden_dim, num_layers)
        checker.call("safetensors load_model(strict=True)", load_model, fresh, path, strict=True)
    fresh.eval()
    with torch.no_grad():
        reloaded = fresh(batch)
    pairs = (
        [("params", reference.params, reloaded.params)]
        if spec.interface == "frame"
        else [("tokens", reference.tokens, reloaded.tokens)]
    )
    if spec.interface == "context" and reference.gate is not None:
        pairs.append(("gate", reference.gate, reloaded.gate))
    for field_name, before, after in pairs:
        checker.expect(
            after is not None and torch.equal(before, after),
            f"outputs differ after a safetensors save/load into a fresh build ({field_name}): state the module "
            "depends on is not in its state_dict (use nn.Parameter / register_buffer)",
        )
    checker.expect(torch.equal(reference.mask, reloaded.mask), "output mask differs after the safetensors round trip")


def _check_condition(
    checker: _Checker,
    spec: ModalitySpec,
    condition: Condition,
    what: str,
    *,
    batch: int,
    horizon: int,
    input_dim: int,
) -> None:
    import torch

    from omg_core.conditioning import Condition

    checker.expect(isinstance(condition, Condition), f"{what} must return a Condition, got {type(condition).__name__}")
    value, mask = condition.value, condition.mask
    checker.expect(mask.dtype == torch.bool, f"{what}: mask must be bool, got {mask.dtype}")
    checker.expect(value.shape[0] == batch, f"{what}: expected batch {batch}, got value {_shape(value)}")
    if spec.interface == "frame":
        checker.expect(
            value.dim() == 3 and value.shape[1] == horizon and value.shape[2] == input_dim,
            f"{what}: frame modality value must be [{batch},{horizon},{input_dim}] ([B,H,input_dim]), got {_shape(value)}",
        )
        checker.expect(
            tuple(mask.shape) in ((batch, horizon), (batch,)),
            f"{what}: frame modality mask must be [{batch},{horizon}] or [{batch}], got {_shape(mask)}",
        )
    else:
        checker.expect(
            mask.dim() == 1 or (mask.dim() == 2 and value.dim() >= 2 and mask.shape[1] == value.shape[1]),
            f"{what}: context modality mask must be [B] or [B,N] matching value {_shape(value)}, got {_shape(mask)}",
        )
    if value.is_floating_point():
        checker.expect(bool(torch.isfinite(value).all()), f"{what}: value has non-finite entries")


def _check_output(
    checker: _Checker,
    spec: ModalitySpec,
    module: nn.Module,
    condition: Condition,
    what: str,
    hidden_dim: int,
    num_layers: int,
    horizon: int,
) -> FrameModulation | ContextTokens:
    import torch
    from torch import Tensor

    from omg_core.conditioning import ContextTokens, FrameModulation

    batch = condition.batch_size
    encoded = checker.call(f"encoder on {what}", module.encoder, condition)
    if spec.interface == "frame":
        checker.expect(
            isinstance(encoded, Tensor) and encoded.dim() == 3 and tuple(encoded.shape[:2]) == (batch, horizon),
            f"frame encoder on {what} must return a Tensor [{batch},{horizon},Dm], got "
            + (str(_shape(encoded)) if isinstance(encoded, Tensor) else type(encoded).__name__),
        )
        output = checker.call(f"encoder + adapter on {what}", module, condition)
        checker.expect(
            isinstance(output, FrameModulation),
            f"frame adapter on {what} must return a FrameModulation, got {type(output).__name__}",
        )
        expected = (batch, num_layers, horizon, output.num_chunks * hidden_dim)
        checker.expect(
            tuple(output.params.shape) == expected,
            f"frame adapter on {what}: params must be [B,layers,H,k*D] = {list(expected)} ({output.kind}), "
            f"got {_shape(output.params)}",
        )
        checker.expect(
            tuple(output.mask.shape) == (batch, horizon),
            f"frame adapter on {what}: mask must be [{batch},{horizon}], got {_shape(output.mask)}",
        )
        checker.expect(bool(torch.isfinite(output.params).all()), f"frame adapter on {what}: non-finite params")
    else:
        checker.expect(
            isinstance(encoded, ContextTokens),
            f"context encoder on {what} must return ContextTokens, got {type(encoded).__name__}",
        )
        output = checker.call(f"encoder + adapter on {what}", module, condition)
        checker.expect(
            isinstance(output, ContextTokens),
            f"context adapter on {what} must return ContextTokens, got {type(output).__name__}",
        )
        checker.expect(
            output.tokens.shape[0] == batch and output.tokens.shape[2] == hidden_dim,
            f"context adapter on {what}: tokens must be [{batch},N,{hidden_dim}], got {_shape(output.tokens)}",
        )
        valid = output.tokens[output.mask]  # [valid tokens, D]
        checker.expect(bool(torch.isfinite(valid).all()), f"context adapter on {what}: non-finite tokens")
    return output


def example_motion_window(
    batch_size: int = 2, *, history_len: int = 10, horizon: int = 60, fps: float = 30.0
) -> MotionWindow:
    """A deterministic :class:`~omg_core.plugins.spec.MotionWindow` of G1 motion for ``from_motion`` tests.

    Sample ``b`` starts at a different place and heading, walks forward at 0.5 m/s while
    turning (0.3 + 0.2·b rad/s) and swings its arms; the anchor is the last history frame.
    """
    import math

    import numpy as np
    import torch

    from omg_core.motion.g1 import G1
    from omg_core.motion.rotations import quat_from_yaw
    from omg_core.plugins.spec import MotionWindow

    g1 = G1.load()
    frames = history_len + horizon
    time = torch.arange(frames, dtype=torch.float64) / fps  # (T,)
    qpos = torch.tensor(np.asarray(g1.stand_qpos), dtype=torch.float64).repeat(batch_size, frames, 1)  # (36,) -> (B, T, 36)
    for b in range(batch_size):
        rate = 0.3 + 0.2 * b
        yaw = 0.7 * b + rate * time  # (T,)
        # integrate a forward speed of 0.5 m/s along the turning heading, from a per-sample start
        qpos[b, :, 0] = 0.4 * b + 0.5 * (torch.sin(yaw) - math.sin(0.7 * b)) / rate
        qpos[b, :, 1] = -0.3 * b - 0.5 * (torch.cos(yaw) - math.cos(0.7 * b)) / rate
        qpos[b, :, 3:7] = quat_from_yaw(yaw)
        swing = 0.4 * torch.sin(2.0 * math.pi * time)
        qpos[b, :, 7 + g1.joint_index("left_shoulder_pitch_joint")] = swing
        qpos[b, :, 7 + g1.joint_index("right_shoulder_pitch_joint")] = -swing
    qpos = qpos.to(torch.float32)
    return MotionWindow(qpos=qpos, anchor_qpos=qpos[:, history_len - 1].clone(), history_len=history_len, fps=fps)


def _perturb(module: nn.Module) -> None:
    """Move every parameter off its init (so zero-init layers stop hiding bugs in the later checks)."""
    import torch

    generator = torch.Generator().manual_seed(_PERTURB_SEED)
    with torch.no_grad():
        for parameter in module.parameters():
            if parameter.is_floating_point():
                noise = torch.randn(parameter.shape, generator=generator, dtype=parameter.dtype)
                parameter.add_(0.1 * noise.to(parameter.device))


@contextmanager
def registered_plugin(plugin: object, name: str | None = None) -> Iterator[PluginInfo]:
    """Register ``plugin`` (an object with @hookimpl functions) for the ``with`` block; yields its PluginInfo."""
    from omg_core.plugins.manager import register_plugin, unregister_plugin

    info = register_plugin(plugin, name=name)
    try:
        yield info
    finally:
        unregister_plugin(info.name)


@contextmanager
def registered_modality(spec: ModalitySpec, *, plugin_name: str | None = None) -> Iterator[ModalitySpec]:
    """Register one ModalitySpec for the ``with`` block (wrapped in a one-hook plugin); yields the spec."""
    from omg_core.plugins.hookspecs import hookimpl

    class _SingleModalityPlugin:
        @hookimpl
        def omg_register_modalities(self, register: Any) -> None:
            register(spec)

    name = plugin_name if plugin_name is not None else f"in-process-{getattr(spec, 'name', type(spec).__name__)}"
    with registered_plugin(_SingleModalityPlugin(), name=name):
        yield spec


def throwaway_venv(path: str | os.PathLike[str]) -> Path:
    """Create a venv at ``path`` that sees the *running* environment's packages; return its python.

    For tests that ``pip install`` a package (a plugin, the repository) without touching the test
    environment: the venv has no pip of its own (``python -m pip`` comes from the running environment,
    offline and fast) and its own site-packages come first, so what is installed into it wins. A plain
    ``--system-site-packages`` venv would see the *base* interpreter's packages instead, which is wrong
    when the tests themselves run inside a virtualenv.
    """
    import subprocess
    import sys

    root = Path(path)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True, timeout=120)
    python = root / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    query = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    child_site = Path(subprocess.run([str(python), "-c", query], capture_output=True, text=True, check=True,
                                     timeout=60).stdout.strip())
    # Every site directory the running interpreter sees, in its order (venv, base when the venv has
    # system site packages, user site). addsitedir, not a bare path: their .pth files (editable installs)
    # must run too. The file sorts after the venv's own .pth files, so the venv's installs come first.
    parents = [entry for entry in dict.fromkeys(sys.path) if entry and Path(entry).name in ("site-packages", "dist-packages")
               and Path(entry).is_dir()]
    lines = [f"import site; site.addsitedir({entry!r})" for entry in parents]
    (child_site / "zz-omg-running-environment.pth").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return python
