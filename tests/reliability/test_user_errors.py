"""Every user mistake of issue 21 is one error line with exit status 2 (130 when interrupted), no traceback."""

from __future__ import annotations

import builtins
import errno
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
import torch
from conftest import REPO, TRAIN_ARGS, assert_user_error, build_args, omg_command, omg_env, tree_bytes
from torch import nn

from omg_core.conditioning import Condition
from omg_core.model.adapters import FiLMAdapter
from omg_core.plugins import ModalityConfig, ModalitySpec
from omg_core.plugins import resolve_modalities

# --------------------------------------------------------------------------- a plugin with bugs


class _BadConfig(ModalityConfig):
    kind: Literal["badwidth"] = "badwidth"


class _IntConfig(ModalityConfig):
    kind: Literal["interrupter"] = "interrupter"


class _Frame(ModalitySpec):
    interface = "frame"

    def input_dim(self, config: Any) -> int:
        return 3

    def build_encoder(self, config: Any, hidden_dim: int) -> nn.Module:
        return nn.Linear(3, 8)

    def build_adapter(self, config: Any, hidden_dim: int, num_layers: int) -> nn.Module:
        return FiLMAdapter(8, hidden_dim, num_layers)

    def null_condition(self, config: Any, batch_size: int, horizon: int) -> Condition:
        return Condition(torch.zeros(batch_size, horizon, 3), torch.zeros(batch_size, horizon, dtype=torch.bool))

    def example_input(self, config: Any, horizon: int, fps: float) -> np.ndarray:
        return np.zeros(3, np.float32)


class BadWidth(_Frame):
    """preprocess() returns 5 channels where input_dim() says 3."""

    name = "badwidth"
    config_class = _BadConfig

    def preprocess(self, raw: Any, config: Any, *, horizon: int, fps: float) -> Condition:
        return Condition(torch.zeros(1, horizon, 5), torch.ones(1, horizon, dtype=torch.bool))


class Interrupter(_Frame):
    """preprocess() raises KeyboardInterrupt (as Ctrl-C arriving while plugin code runs)."""

    name = "interrupter"
    config_class = _IntConfig

    def preprocess(self, raw: Any, config: Any, *, horizon: int, fps: float) -> Condition:
        raise KeyboardInterrupt


@pytest.fixture
def buggy_model(tmp_path):
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.model.pretrained import save_pretrained
    from omg_core.motion.normalizer import Normalizer
    from omg_core.testing import registered_modality

    with registered_modality(BadWidth()), registered_modality(Interrupter()):
        torch.manual_seed(0)
        model = OMGDenoiser("tiny", resolve_modalities(["badwidth", "interrupter"]))
        yield save_pretrained(model, tmp_path / "buggy", normalizer=Normalizer(np.zeros(125), np.ones(125)))


def test_plugin_preprocess_with_the_wrong_width(cli, buggy_model, tmp_path):
    code, _, err = cli("generate", "--model", buggy_model, "--input", "badwidth=1", "--out", tmp_path / "x.npz")
    assert_user_error(code, err, "modality 'badwidth'", "[1, 60, 5]", "[1, 60, 3]")
    assert not (tmp_path / "x.npz").exists()


def test_keyboard_interrupt_inside_a_plugin(cli, buggy_model, tmp_path):
    code, _, err = cli("generate", "--model", buggy_model, "--input", "interrupter=1", "--out", tmp_path / "x.npz")
    assert_user_error(code, err, "interrupted", status=130)
    assert not (tmp_path / "x.npz").exists()


# --------------------------------------------------------------------------- generate options


def test_random_bytes_as_config_json(cli, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(REPO / "omg_core" / "assets" / "models" / "default", model)
    (model / "config.json").write_bytes(bytes(range(256))[::-1] * 4)
    code, _, err = cli("generate", "--model", model, "--text", "hi", "--out", tmp_path / "x.npz")
    assert_user_error(code, err, "config.json", "not a UTF-8 text file")
    (model / "config.json").write_text('{"format": "omg-checkpoint", "fps": "30"')
    code, _, err = cli("generate", "--model", model, "--text", "hi", "--out", tmp_path / "x.npz")
    assert_user_error(code, err, "config.json", "not valid JSON")


@pytest.mark.parametrize("device", ["cuda/foo", "gpu", "cpu:1", "cuda:99"])
def test_bad_devices(cli, tmp_path, device):
    code, _, err = cli("generate", "--device", device, "--text", "hi", "--out", tmp_path / "x.npz")
    assert_user_error(code, err, f"device {device!r}")


def test_seed_out_of_range(cli, tmp_path):
    code, _, err = cli("generate", "--seed", str(2**64), "--text", "hi", "--out", tmp_path / "x.npz")
    assert code == 2 and "Traceback" not in err and "--seed" in err
    code, _, err = cli("generate", "--seed", "-1", "--text", "hi", "--out", tmp_path / "x.npz")
    assert code == 2 and "--seed" in err
    from omg_core.errors import ConfigError
    from omg_core.runtime.pipeline import check_seed

    assert check_seed(2**64 - 1) == 2**64 - 1
    for bad in (2**64, -1, 1.5, True):
        with pytest.raises(ConfigError, match="seed"):
            check_seed(bad)


@pytest.mark.parametrize("guidance", ["-1", "text=-0.5", "nan"])
def test_negative_or_nan_guidance_is_rejected_before_loading(cli, tmp_path, guidance):
    code, _, err = cli("generate", "--text", "hi", "--guidance", guidance, "--out", tmp_path / "x.npz")
    assert_user_error(code, err, "guidance")
    from omg_core.errors import ConfigError
    from omg_core.runtime.pipeline import resolve_guidance

    with pytest.raises(ConfigError, match="must be >= 0"):
        resolve_guidance(-1.0, ["text"], {"text": 3.0})
    with pytest.raises(ConfigError, match="must be >= 0"):
        resolve_guidance({"text": -2}, ["text"], {"text": 3.0})


# --------------------------------------------------------------------------- data


def test_data_build_of_a_missing_folder(cli, tmp_path):
    code, _, err = cli("data", "build", "/nonexistent", "--out", tmp_path / "x")
    assert_user_error(code, err, "/nonexistent", "does not exist")


def _edit_manifest(dataset: Path, edit) -> None:
    manifest = json.loads((dataset / "manifest.json").read_text())
    edit(manifest)
    manifest.pop("digest", None)  # an old-style manifest: no digest to catch the edit, the schema must
    (dataset / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda m: m.update(fps="abc"), "field 'fps': Input should be a valid number"),
        (lambda m: m.update(fps=0), "field 'fps': Input should be greater than 0"),
        (lambda m: m.update(fps=float("nan")), "field 'fps'"),
        (lambda m: m.pop("format"), "field 'format' is not 'omg-dataset'"),
        (lambda m: m["window"].update(history="10"), "field 'window.history'"),
        (lambda m: m.update(surprise=1), "field 'surprise': Extra inputs are not permitted"),
    ],
    ids=["fps-abc", "fps-0", "fps-nan", "no-format", "history-string", "unknown-field"],
)
def test_bad_manifest_fields_stop_training_before_it_starts(cli, dataset_copy, tmp_path, edit, needle):
    _edit_manifest(dataset_copy, edit)
    run = tmp_path / "run"
    code, _, err = cli("train", "--data", dataset_copy, "--out", run, *TRAIN_ARGS, "--steps", "2")
    assert_user_error(code, err, "manifest.json", needle)
    assert not (run / "checkpoints").exists()
    code, _, err = cli("data", "info", dataset_copy)
    assert_user_error(code, err, needle)


def test_an_edited_manifest_is_caught_by_its_digest(cli, dataset_copy):
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    manifest["fps"] = 60.0  # valid, but not what was built
    (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
    code, _, err = cli("data", "info", dataset_copy)
    assert_user_error(code, err, "digest does not match")


def test_eval_motions_manifest_without_format(cli, rel_dataset, tmp_path):
    from omg_core.motion.io import Motion, save_motion

    folder = tmp_path / "motions"
    qpos = np.tile(np.r_[0, 0, 0.8, 1, 0, 0, 0, np.zeros(29)].astype(np.float32), (90, 1))
    save_motion(folder / "a.npz", Motion(qpos, 30.0))
    (folder / "manifest.json").write_text(json.dumps({"samples": [{"clip": "x", "start": 0, "file": "a.npz"}]}))
    code, _, err = cli("eval", "--motions", folder, "--data", rel_dataset, "--task", "text", "--no-sim")
    assert_user_error(code, err, "no field 'format'")
    (folder / "manifest.json").write_text(json.dumps(
        {"format": "omg-eval-manifest", "format_version": 1,
         "samples": [{"clip": "x", "start": 0, "file": "../../../etc/passwd"}]}))
    code, _, err = cli("eval", "--motions", folder, "--data", rel_dataset, "--task", "text", "--no-sim")
    assert_user_error(code, err, "must be a relative path inside")


# --------------------------------------------------------------------------- disk full


class _FullDisk:
    """An ENOSPC shim: files opened for writing accept ``budget`` bytes in all, then fail as a full disk would."""

    def __init__(self, budget: int) -> None:
        self.left = budget

    def wrap(self, handle: Any) -> Any:
        shim = self

        class Handle:
            def __getattr__(self, name: str) -> Any:
                return getattr(handle, name)

            def __enter__(self) -> Any:
                handle.__enter__()
                return self

            def __exit__(self, *exc: Any) -> Any:
                return handle.__exit__(*exc)

            def __iter__(self) -> Any:
                return iter(handle)

            def write(self, data: Any) -> int:
                size = len(data) if not isinstance(data, memoryview) else data.nbytes
                if size > shim.left:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                shim.left -= size
                return handle.write(data)

        return Handle()

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        real_open, real_fdopen = builtins.open, os.fdopen

        def writing(mode: str) -> bool:
            return any(flag in mode for flag in "wax+")

        def shim_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
            handle = real_open(file, mode, *args, **kwargs)
            return self.wrap(handle) if writing(mode) else handle

        def shim_fdopen(fd: int, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
            handle = real_fdopen(fd, mode, *args, **kwargs)
            return self.wrap(handle) if writing(mode) else handle

        def no_space(*args: Any) -> None:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(builtins, "open", shim_open)
        monkeypatch.setattr(os, "fdopen", shim_fdopen)
        monkeypatch.setattr(os, "posix_fallocate", no_space)


@pytest.mark.parametrize("budget", [0, 20_000, 400_000])
def test_disk_full_during_a_rebuild_keeps_the_old_dataset(cli, rel_source, tmp_path, g1_moves_dir, monkeypatch,
                                                          budget):
    out = tmp_path / "ds"
    assert cli(*build_args(rel_source, out, g1_moves_dir))[0] == 0
    before = tree_bytes(out)
    _FullDisk(budget).install(monkeypatch)
    code, _, err = cli(*build_args(rel_source, out, g1_moves_dir, "--overwrite", "--val-fraction", "0.5"))
    monkeypatch.undo()
    assert_user_error(code, err, "no space left on the device", "nothing was replaced")
    assert tree_bytes(out) == before  # the dataset that was there is untouched
    assert not [p for p in tmp_path.rglob("*.tmp")], "a temporary file was left behind"
    assert cli(*build_args(rel_source, out, g1_moves_dir, "--overwrite", "--val-fraction", "0.5"))[0] == 0


def test_disk_full_while_saving_a_motion_keeps_the_old_file(tmp_path, monkeypatch):
    from omg_core.errors import DiskFullError
    from omg_core.motion.io import Motion, save_motion

    path = tmp_path / "m.npz"
    qpos = np.tile(np.r_[0, 0, 0.8, 1, 0, 0, 0, np.zeros(29)].astype(np.float32), (60, 1))
    save_motion(path, Motion(qpos, 30.0))
    before = path.read_bytes()
    _FullDisk(1000).install(monkeypatch)
    with pytest.raises(DiskFullError, match="m.npz: no space left"):
        save_motion(path, Motion(qpos * 2, 30.0))
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]


def _tmpfs_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                           capture_output=True, check=False)
    return probe.returncode == 0


@pytest.mark.skipif(not _tmpfs_available(), reason="needs unprivileged mount namespaces (unshare -rm) for a tmpfs")
@pytest.mark.parametrize(("size", "fits"), [("64k", False), ("300k", False), ("600k", False), ("8m", True)])
def test_disk_full_on_a_real_tiny_tmpfs(tmp_path, rel_source, g1_moves_dir, size, fits):
    mount = tmp_path / "tiny"
    mount.mkdir()
    build = " ".join(omg_command(*build_args(rel_source, mount / "ds", g1_moves_dir)))
    script = f"mount -t tmpfs -o size={size} tmpfs {mount} && {build}; echo rc=$? >&2; ls -a {mount} >&2"
    result = subprocess.run(["unshare", "-rm", "sh", "-c", script], env=omg_env(), capture_output=True, text=True,
                            timeout=300, check=False)
    assert "Traceback" not in result.stderr and "Bus error" not in result.stderr, result.stderr  # never SIGBUS
    if fits:
        assert "rc=0" in result.stderr, result.stderr
    else:
        assert "rc=2" in result.stderr and "no space left on the device" in result.stderr, result.stderr
        assert "\nds\n" not in result.stderr  # no half-built dataset under the final name


# --------------------------------------------------------------------------- the error path itself


def test_omg_debug_adds_the_traceback(tmp_path):
    result = subprocess.run(omg_command("data", "info", tmp_path / "nope"), env=omg_env(OMG_DEBUG="1"),
                            capture_output=True, text=True, check=False, timeout=120)
    assert result.returncode == 2 and "Traceback" in result.stderr and "error: " in result.stderr
    result = subprocess.run(omg_command("data", "info", tmp_path / "nope"), env=omg_env(),
                            capture_output=True, text=True, check=False, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_an_internal_error_is_one_line_with_status_1(cli, monkeypatch, tmp_path):
    import omg_core.cli.data as data_cli

    def broken(*args: Any, **kwargs: Any) -> None:
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr("omg_core.data.store.DatasetStore.open", broken)
    assert data_cli is not None
    code, _, err = cli("data", "info", tmp_path)
    assert_user_error(code, err, "internal error (ZeroDivisionError: a bug)", "OMG_DEBUG=1", status=1)


def test_a_run_config_edited_to_the_wrong_type_is_refused_on_resume(cli, rel_dataset, tmp_path):
    run = tmp_path / "run"
    assert cli("train", "--data", rel_dataset, "--out", run, *TRAIN_ARGS, "--steps", "2")[0] == 0
    saved = json.loads((run / "train_config.json").read_text())
    saved["batch_size"] = "4"  # lax parsing would take it; omg wrote an int
    (run / "train_config.json").write_text(json.dumps(saved))
    code, _, err = cli("train", "--out", run, "--resume", "--steps", "4")
    assert_user_error(code, err, "train_config.json", "invalid run config", "field 'batch_size'")
