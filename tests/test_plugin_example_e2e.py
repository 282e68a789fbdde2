"""The plugin author's whole flow with plugins_example/omg-waypoint, in-process:

pretrain a tiny model -> ``omg finetune --modality waypoint`` on g1-moves (targets derived from the
clips' own root paths) -> ``omg generate --waypoint FILE`` and ``OMG.generate(waypoint=...)``.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)

from omg_core.cli.main import main
from omg_core.model.pretrained import load_pretrained
from omg_core.runtime.pipeline import OMG
from omg_core.testing import registered_plugin

SRC = Path(__file__).resolve().parents[1] / "plugins_example" / "omg-waypoint" / "src"
FAST = [
    "--set", "precision=fp32", "--set", "logging.every=1", "--set", "validation.max_batches=1",
    "--set", "lr_schedule.warmup_steps=1", "--set", "checkpoint.every=100", "--batch-size", "4",
]


@pytest.fixture(scope="module")
def waypoint_plugin():
    if str(SRC) not in sys.path:
        sys.path.insert(0, str(SRC))
    with registered_plugin(importlib.import_module("omg_waypoint"), name="omg-waypoint-e2e"):
        yield


@pytest.fixture(scope="module")
def finetuned(waypoint_plugin, tmp_path_factory, train_dataset_dir):  # noqa: F811
    root = tmp_path_factory.mktemp("waypoint-e2e")
    base, tuned = root / "base", root / "tuned"
    assert main(["train", "--data", str(train_dataset_dir), "--out", str(base), "--preset", "tiny", "--steps", "2",
                 *FAST]) == 0
    return base, tuned


def test_finetune_then_generate_with_a_waypoint_file(finetuned, train_dataset_dir, tmp_path, capsys):  # noqa: F811
    base, tuned = finetuned
    capsys.readouterr()
    code = main(["finetune", "--modality", "waypoint", "--from", str(base), "--data", str(train_dataset_dir),
                 "--out", str(tuned), "--steps", "3", "--lr", "1e-3", "--json", *FAST])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    info = json.loads(captured.out)["extra"]["finetune"]
    assert info["modality"] == "waypoint" and info["added"] and info["step0_max_abs_change"] == 0.0
    assert "null condition is used" not in captured.err  # the targets were derived, not left null

    model, _, _ = load_pretrained(tuned)
    assert model.modality_names == ["waypoint"]
    assert float(model.modality_modules["waypoint"].adapter.fc2.weight.detach().abs().max()) > 0  # the zero-init adapter trained

    path = tmp_path / "goal.json"
    path.write_text(json.dumps({"waypoints": [{"t": 1.0, "xy": [0.4, 0.1]}, {"t": 2.0, "xy": [0.8, 0.3],
                                                                           "heading": 0.4}]}))
    out = tmp_path / "walk.npz"
    code = main(["generate", "--model", str(tuned), "--waypoint", str(path), "--out", str(out), "--seconds", "2",
                 "--steps", "3", "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["conditions"] == {"waypoint": "Waypoints"} and summary["frames"] == 60

    # the condition reaches the model: the waypoint branch differs from the null branch
    pipe = OMG.from_pretrained(tuned)
    with_goal = pipe.generate(waypoint={"path": str(path)}, seconds=2, steps=3, seed=0).qpos
    elsewhere = pipe.generate(waypoint={"t": [2.0], "xy": [[-0.8, -0.5]]}, seconds=2, steps=3, seed=0).qpos
    without = pipe.generate(seconds=2, steps=3, seed=0).qpos
    assert np.isfinite(with_goal).all()
    assert float(np.abs(with_goal - without).max()) > 1e-6
    assert float(np.abs(with_goal - elsewhere).max()) > 1e-6
    from_cli = np.load(out)["qpos"]
    np.testing.assert_allclose(from_cli, pipe.generate(waypoint={"path": str(path)}, seconds=2, steps=3, seed=0).qpos,
                               atol=1e-5)


def test_finetune_on_plain_motion_derives_pico_too(finetuned, train_dataset_dir, tmp_path, capsys):  # noqa: F811
    """The first-party pico modality uses the same hook: its G1 proxy devices come from each window."""
    base, _ = finetuned
    run = tmp_path / "pico"
    code = main(["finetune", "--modality", "pico", "--from", str(base), "--data", str(train_dataset_dir),
                 "--out", str(run), "--steps", "1", "--json", *FAST])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert json.loads(captured.out)["extra"]["finetune"]["modality"] == "pico"
    model, _, _ = load_pretrained(run)
    assert torch.count_nonzero(model.modality_modules["pico"].adapter.fc2.weight) > 0
