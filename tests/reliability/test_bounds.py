"""Every input has a bound, checked before memory is allocated (omg_core.limits, docs/limits.md; issue 21)."""

from __future__ import annotations

import os
import resource
import re
import time
import wave
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, assert_user_error

from omg_core import limits
from omg_core.errors import ConfigError, InputFileError, LimitExceededError

STAND = np.r_[0, 0, 0.8, 1, 0, 0, 0, np.zeros(29)].astype(np.float32)


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _npz_with_header(path: Path, shape: tuple[int, ...], payload: int = 4096, compress: bool = False) -> Path:
    """A qpos .npz whose .npy header claims ``shape``; only ``payload`` bytes of data follow (zeros)."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=method) as archive:
        with archive.open("qpos.npy", "w", force_zip64=True) as handle:
            np.lib.format.write_array_header_1_0(handle, {"descr": "<f4", "fortran_order": False, "shape": shape})
            chunk = b"\0" * (1 << 20)
            while payload > 0:
                handle.write(chunk[: min(payload, len(chunk))])
                payload -= len(chunk)
    return path


def test_generate_seconds_is_bounded_before_the_model_loads(cli, tmp_path, monkeypatch):
    from omg_core.runtime.pipeline import OMG

    monkeypatch.setattr(OMG, "from_pretrained", classmethod(lambda *a, **k: pytest.fail("loaded a model")))
    begin = time.monotonic()
    code, _, err = cli("generate", "--text", "a kick", "--seconds", "1e9", "--out", tmp_path / "x.npz")
    assert_user_error(code, err, "generate_seconds", "OMG_MAX_GENERATE_SECONDS")
    assert time.monotonic() - begin < 10
    monkeypatch.setenv("OMG_MAX_GENERATE_SECONDS", "1e10")
    with pytest.raises(LimitExceededError, match="not a finite number"):
        limits.check_seconds(float("inf"), "seconds")
    limits.check_seconds(1e9, "seconds")  # raised by the variable


def test_the_pipeline_bounds_seconds_too():
    from omg_core.runtime.pipeline import OMG

    pipe = OMG.from_pretrained()
    with pytest.raises(LimitExceededError, match="generate_seconds"):
        pipe.generate(text="a kick", seconds=1e9, steps=2)
    with pytest.raises(LimitExceededError, match="generate_seconds"):
        next(iter(pipe.stream(conditions={"text": "a kick"}, seconds=1e7, steps=2)))


def test_a_header_claiming_1e12_frames_is_refused_without_allocating(cli, tmp_path):
    path = _npz_with_header(tmp_path / "huge.npz", (10**12, 36))
    before = _peak_rss_mib()
    code, _, err = cli("motion", "info", path)
    assert_user_error(code, err, "huge.npz", "decompressed_bytes", "OMG_MAX_DECOMPRESSED_BYTES")
    assert _peak_rss_mib() - before < 64
    small = _npz_with_header(tmp_path / "lying.npz", (1000, 36), payload=4096)  # within the bound, but truncated
    code, _, err = cli("motion", "info", small)
    assert_user_error(code, err, "lying.npz", "header declares")


def test_a_zip_bomb_is_refused_before_it_inflates(cli, tmp_path, monkeypatch):
    # 64 MiB of zeros in ~64 KiB; with the bound at 16 MiB the same check refuses a 4 MB -> 4 GB bomb at 2 GiB
    bomb = _npz_with_header(tmp_path / "bomb.npz", (466_034, 36), payload=466_034 * 36 * 4, compress=True)
    assert bomb.stat().st_size < 200_000
    monkeypatch.setenv("OMG_MAX_DECOMPRESSED_BYTES", str(16 << 20))
    before = _peak_rss_mib()
    code, _, err = cli("motion", "info", bomb)
    assert_user_error(code, err, "bomb.npz", "once decompressed", "16.0 MiB", "decompressed_bytes")
    assert _peak_rss_mib() - before < 32
    monkeypatch.setenv("OMG_MAX_DECOMPRESSED_BYTES", str(128 << 20))
    code, _, err = cli("motion", "info", bomb)  # raised: it loads (and is a real, if odd, 4.3 h standing clip)
    assert "decompressed_bytes" not in err


def _fifo(tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    os.mkfifo(path)
    return path


@pytest.mark.parametrize(
    "make",
    [
        lambda tmp: _link(tmp / "zero.csv", "/dev/zero"),
        lambda tmp: _link(tmp / "zero.npz", "/dev/zero"),
        lambda tmp: _fifo(tmp, "pipe.csv"),
        lambda tmp: _mkdir(tmp / "folder.csv"),
    ],
    ids=["dev-zero-csv", "dev-zero-npz", "fifo", "directory"],
)
def test_devices_fifos_and_folders_are_not_read_as_motion(cli, tmp_path, make):
    path = make(tmp_path)
    begin = time.monotonic()
    code, _, err = cli("motion", "info", path)
    assert_user_error(code, err, str(path), "not a regular file" if "folder" not in path.name else "directory")
    assert time.monotonic() - begin < 10  # refused, not read forever


def _link(path: Path, target: str) -> Path:
    path.symlink_to(target)
    return path


def _mkdir(path: Path) -> Path:
    path.mkdir()
    return path


def test_non_regular_inputs_of_every_modality_are_refused(tmp_path):
    from omg_modalities.audio.io import read_audio
    from omg_modalities.human_ref.reference import load_human_reference
    from omg_modalities.vision.preprocess import load_image

    from omg_core.plugins import ConditionError

    zero = _link(tmp_path / "zero.wav", "/dev/zero")
    for load in (read_audio, load_image):
        with pytest.raises((ConditionError, InputFileError), match="not a regular file|no such"):
            load(zero)
    with pytest.raises(ConditionError):
        load_human_reference(_link(tmp_path / "zero.npy", "/dev/zero"), fps=30.0)
    with pytest.raises(InputFileError, match="not a regular file"):
        limits.read_bytes("/dev/zero")


def _wav(path: Path, seconds: float, rate: int = 8000) -> Path:
    with wave.open(str(path), "wb") as handle:
        handle.setnchannels(1)
        handle.setsampwidth(2)
        handle.setframerate(rate)
        handle.writeframes(b"\0\0" * int(seconds * rate))
    return path


def test_audio_length_is_bounded_before_decoding(tmp_path, monkeypatch):
    from omg_modalities.audio.io import read_audio

    path = _wav(tmp_path / "long.wav", 3.0)
    monkeypatch.setenv("OMG_MAX_AUDIO_SECONDS", "2")
    with pytest.raises(LimitExceededError, match=r"long.wav: 3 s is more than the limit of 2 s \(audio_seconds\)"):
        read_audio(path)
    monkeypatch.setenv("OMG_MAX_AUDIO_SECONDS", "4")
    assert read_audio(path)[0].shape == (24000,)


def test_image_size_is_bounded_before_decoding(tmp_path, monkeypatch):
    from PIL import Image

    from omg_modalities.vision.preprocess import load_image

    path = tmp_path / "big.png"
    Image.new("RGB", (2000, 1500)).save(path)
    monkeypatch.setenv("OMG_MAX_IMAGE_PIXELS", "1000000")
    with pytest.raises(LimitExceededError, match=r"big.png \(2000x1500\): 3000000 pixels is more than the limit"):
        load_image(path)
    monkeypatch.delenv("OMG_MAX_IMAGE_PIXELS")
    assert load_image(path).shape == (1500, 2000, 3)


def test_motion_frames_and_resampling_are_bounded(tmp_path, monkeypatch):
    from omg_core.motion.io import load_motion, resample_qpos

    csv = tmp_path / "clip.csv"
    row = ",".join(["0"] * 6 + ["1"] + ["0"] * 29)
    csv.write_text("\n".join([row] * 50) + "\n")
    monkeypatch.setenv("OMG_MAX_MOTION_FRAMES", "20")
    with pytest.raises(LimitExceededError, match="motion_frames"):
        load_motion(csv)
    monkeypatch.setenv("OMG_MAX_MOTION_FRAMES", "1000")
    with pytest.raises(LimitExceededError, match="resampling 50 frames from 0.01 to 30 fps"):
        resample_qpos(np.tile(STAND, (50, 1)).astype(np.float64), 0.01, 30.0)


def test_file_size_is_bounded(tmp_path, monkeypatch):
    path = tmp_path / "clip.csv"
    path.write_bytes(b"0," * 5000)
    monkeypatch.setenv("OMG_MAX_FILE_BYTES", "1000")
    with pytest.raises(LimitExceededError, match="clip.csv: 10000 bytes is more than the limit of 1000 bytes"):
        limits.read_bytes(path)


@pytest.mark.parametrize("value", ["abc", "-1", "0", "nan", "inf"])
def test_a_bad_bound_variable_is_a_config_error(monkeypatch, value):
    monkeypatch.setenv("OMG_MAX_AUDIO_SECONDS", value)
    with pytest.raises(ConfigError, match="OMG_MAX_AUDIO_SECONDS"):
        limits.limit("audio_seconds")


def test_docs_limits_lists_every_bound_with_its_default_and_variable():
    page = (REPO / "docs" / "limits.md").read_text(encoding="utf-8")
    for spec in limits.LIMITS.values():
        row = next((line for line in page.splitlines() if f"`{spec.name}`" in line), None)
        assert row is not None, f"docs/limits.md does not list {spec.name}"
        assert f"`{spec.env}`" in row
        numbers = {int(n.replace(",", "").replace("_", "")) for n in re.findall(r"\d[\d,_]*", row)}
        assert int(spec.default) in numbers or int(spec.default) >> 20 in numbers, row
