"""``omg generate`` with plugin modalities: ``--NAME VALUE`` options, their help, usage errors, ``--render`` alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
from plugin_fixtures import constant_plugin_module
from test_runtime_pipeline import build_checkpoint

from omg_core.cli.main import main
from omg_core.motion.io import load_motion
from omg_core.testing import registered_plugin

FAST = ["--seconds", "0.5", "--steps", "2", "--seed", "3"]


@pytest.fixture(scope="module")
def plugin():
    with registered_plugin(constant_plugin_module(), name="omg-constant-generate-cli"):
        yield


@pytest.fixture(scope="module")
def run_dir(plugin, tmp_path_factory, g1_models_dir):
    return build_checkpoint(tmp_path_factory.mktemp("run") / "tiny", g1_models_dir / "stats" / "g1_125d_stats.json")


def _run(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_plugin_option_is_the_same_as_input(run_dir, tmp_path, capsys):
    outputs = {}
    for label, given in {"option": ["--tag", "dance"], "equals": ["--tag=dance"], "input": ["--input", "tag=dance"],
                         "none": []}.items():
        out = tmp_path / f"{label}.npz"
        code, stdout, err = _run(capsys, ["generate", "--model", str(run_dir), "--out", str(out), *given, *FAST, "--json"])
        assert code == 0, err
        summary = json.loads(stdout)
        assert summary["conditions"] == ({} if label == "none" else {"tag": "dance"})
        outputs[label] = load_motion(out).qpos
    np.testing.assert_array_equal(outputs["option"], outputs["input"])
    np.testing.assert_array_equal(outputs["equals"], outputs["input"])
    assert not np.array_equal(outputs["option"], outputs["none"])  # the tag really conditions the model


def test_help_lists_the_plugin_options(plugin, capsys):
    code, out, _ = _run(capsys, ["generate", "--help"])
    assert code == 0
    assert "Modality options" in out
    assert "--tag VALUE" in out and "--constant VALUE" in out and "omg-constant" in out
    # the built-ins are plugins like any other: the same generic options, and their own declared ones
    assert "--text VALUE" in out and "--pico VALUE" in out and "--human-ref-fps VALUE" in out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--out", "x.npz", "--foo", "1"], "No such option: --foo. Modality options: "),
        (["--out", "x.npz", "--tag"], "Option '--tag' requires a VALUE"),
        (["--out", "x.npz", "stray"], "unexpected argument 'stray'"),
        (["--tag", "dance"], "give --out MOTION.npz, --render"),
        (["--out", "x.npz", "--tag", "walk", "--input", "tag=run"], "given twice (--input and --tag)"),
        (["--out", "x.npz", "--tag", "flying"], "tag: unknown label 'flying'"),
    ],
)
def test_usage_errors_are_clear(run_dir, tmp_path, capsys, monkeypatch, extra, message):
    monkeypatch.chdir(tmp_path)
    code, _, err = _run(capsys, ["generate", "--model", str(run_dir), *extra, *FAST])
    assert code == 2, err
    assert message in err and "Traceback" not in err, err
    assert not (tmp_path / "x.npz").exists()


def test_unknown_option_lists_what_is_available(run_dir, capsys):
    _, _, err = _run(capsys, ["generate", "--model", str(run_dir), "--out", "x.npz", "--smell", "roses"])
    assert "--constant" in err and "--tag" in err and "--vision" in err


@pytest.mark.render
def test_render_without_out(run_dir, tmp_path, capsys, monkeypatch):
    from omg_core.sim.render import RenderError, available_backend

    try:
        available_backend()
    except RenderError as exc:
        pytest.skip(f"no OpenGL backend: {exc}")
    monkeypatch.chdir(tmp_path)
    picture = tmp_path / "pose.png"
    code, out, err = _run(capsys, ["generate", "--model", str(run_dir), "--tag", "walk", "--render", str(picture),
                                   *FAST, "--json"])
    assert code == 0, err
    summary = json.loads(out)
    assert summary["out"] is None and summary["render"] == str(picture) and picture.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pose.png"]  # no motion file written
