"""Nothing a user types deletes data: --overwrite replaces only what omg wrote, never an input; outputs are
checked before any work (issue 21, "Data loss")."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import assert_user_error, build_args, copy_clips, tree_bytes


def _precious(folder: Path) -> dict[str, bytes]:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "thesis.txt").write_text("years of work")
    (folder / "sub").mkdir(exist_ok=True)
    (folder / "sub" / "data.bin").write_bytes(b"\x00\x01" * 1000)
    return tree_bytes(folder)


def test_build_overwrite_refuses_a_folder_omg_did_not_write(cli, rel_source, tmp_path, g1_moves_dir):
    victim = tmp_path / "victim"
    before = _precious(victim)
    code, _, err = cli(*build_args(rel_source, victim, g1_moves_dir, "--overwrite"))
    assert_user_error(code, err, str(victim), "not an omg dataset")
    assert tree_bytes(victim) == before
    assert not (tmp_path / "victim.partial").exists()  # refused before any work


def test_build_overwrite_never_deletes_its_own_source(cli, tmp_path, g1_moves_dir):
    source = copy_clips(g1_moves_dir, tmp_path / "moves")
    before = tree_bytes(source)
    code, _, err = cli(*build_args(source, source, g1_moves_dir, "--overwrite"))
    assert_user_error(code, err, "is the input")
    parent = tmp_path  # an --out that *contains* the source is refused too
    code, _, err = cli(*build_args(source, parent, g1_moves_dir, "--overwrite"))
    assert_user_error(code, err, "contains the input")
    assert tree_bytes(source) == before


def test_build_overwrite_replaces_a_dataset_and_keeps_sources_next_to_it(cli, rel_source, tmp_path, g1_moves_dir):
    out = tmp_path / "ds"
    assert cli(*build_args(rel_source, out, g1_moves_dir))[0] == 0
    code, _, err = cli(*build_args(rel_source, out, g1_moves_dir))
    assert_user_error(code, err, "already exists", "--overwrite")
    assert cli(*build_args(rel_source, out, g1_moves_dir, "--overwrite", "--val-fraction", "0.5"))[0] == 0
    import json

    assert json.loads((out / "manifest.json").read_text())["build_options"]["val_fraction"] == 0.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no .old / .partial left behind


def test_filter_overwrite_refuses_a_foreign_folder_and_the_input(cli, rel_dataset, tmp_path):
    victim = tmp_path / "victim"
    before = _precious(victim)
    code, _, err = cli("data", "filter", rel_dataset, "--out", victim, "--overwrite", "--workers", "1",
                       "--max-clips", "1")
    assert_user_error(code, err, "not an omg dataset")
    assert tree_bytes(victim) == before
    code, _, err = cli("data", "filter", rel_dataset, "--out", rel_dataset, "--overwrite", "--workers", "1")
    assert_user_error(code, err, "must differ from the input")


def test_generate_checks_its_output_before_sampling(cli, tmp_path, monkeypatch):
    from omg_core.runtime.pipeline import OMG

    def no_work(*args, **kwargs):
        raise AssertionError("the model was loaded although the output cannot be written")

    monkeypatch.setattr(OMG, "from_pretrained", classmethod(no_work))
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    code, _, err = cli("generate", "--text", "a kick", "--out", blocker / "x.npz")
    assert_user_error(code, err, "--out", "is a file, not a folder", "nothing was generated")
    code, _, err = cli("generate", "--text", "a kick", "--out", tmp_path / "motion.csv")
    assert_user_error(code, err, ".npz")
    code, _, err = cli("generate", "--text", "a kick", "--render", tmp_path / "x.avi")
    assert_user_error(code, err, "--render")
    (tmp_path / "folder.npz").mkdir()
    code, _, err = cli("generate", "--text", "a kick", "--out", tmp_path / "folder.npz")
    assert_user_error(code, err, "is a directory")
    assert blocker.read_text() == "x" and not list(tmp_path.glob(".*probe"))


@pytest.mark.parametrize("command", ["render", "track", "export"])
def test_other_writers_check_their_output_first(cli, tmp_path, command):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    motion = tmp_path / "m.npz"
    args = {
        "render": ("render", motion, "--out", blocker / "x.gif"),
        "track": ("track", motion, "--out", blocker / "x.npz"),
        "export": ("export", "onnx", "--model", tmp_path, "--out", blocker / "x.onnx"),
    }[command]
    code, _, err = cli(*args)
    assert_user_error(code, err, "is a file, not a folder")


def test_saving_a_checkpoint_over_a_foreign_folder_is_refused(tmp_path):
    from omg_core.errors import CheckpointError
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.model.pretrained import save_pretrained

    victim = tmp_path / "victim"
    before = _precious(victim)
    with pytest.raises(CheckpointError, match="not an omg checkpoint"):
        save_pretrained(OMGDenoiser("tiny"), victim)
    assert tree_bytes(victim) == before
    assert [p.name for p in tmp_path.iterdir()] == ["victim"]
