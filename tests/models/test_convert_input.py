"""``convert-official`` on inputs that are not what it expects: --unsafe-load is suggested only where it can
help (a real torch checkpoint whose stored objects the safe loader refuses)."""

import argparse
import pickle
import zipfile

import torch

from monocd.cli import main
from monocd.models.convert import is_torch_file

HINT = "--unsafe-load"


def convert(path, tmp_path, capsys, *extra):
    rc = main(["convert-official", str(path), str(tmp_path / "out.pth"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and not (tmp_path / "out.pth").exists()
    return err


def test_files_that_are_not_checkpoints_get_no_unsafe_load_hint(tmp_path, capsys):
    text = tmp_path / "notes.pth"
    text.write_text("hello, not a checkpoint\n")
    other_zip = tmp_path / "archive.pth"
    with zipfile.ZipFile(other_zip, "w") as z:
        z.writestr("weights/readme.txt", "x")
    plain_pickle = tmp_path / "plain.pth"
    plain_pickle.write_bytes(pickle.dumps({"model": [1, 2, 3]}))
    for path in (text, other_zip, plain_pickle):
        assert not is_torch_file(path)
        err = convert(path, tmp_path, capsys)
        assert f"{path}: not a PyTorch checkpoint" in err, err
        assert HINT not in err, err
        # and --unsafe-load would not read it either
        assert "not a PyTorch checkpoint" in convert(path, tmp_path, capsys, "--unsafe-load")


def test_a_checkpoint_the_safe_loader_refuses_gets_the_hint_in_one_line(tmp_path, capsys):
    path = tmp_path / "released.pth"
    torch.save({"model": {"w": torch.zeros(2)}, "args": argparse.Namespace(lr=1)}, path)
    assert is_torch_file(path)
    err = convert(path, tmp_path, capsys)
    assert "the safe loader refuses an object stored in the checkpoint" in err and "argparse.Namespace" in err
    assert err.rstrip().endswith("if you trust the file, retry with --unsafe-load") and len(err.splitlines()) == 1
    # with the flag the file is read, and the error is about its content (no hint again)
    err = convert(path, tmp_path, capsys, "--unsafe-load")
    assert "not a MonoCD/MonoFlex state dict" in err and HINT not in err


def test_both_torch_save_formats_are_recognised(tmp_path):
    new, legacy = tmp_path / "new.pth", tmp_path / "legacy.pth"
    torch.save({"w": torch.ones(1)}, new)
    torch.save({"w": torch.ones(1)}, legacy, _use_new_zipfile_serialization=False)
    assert is_torch_file(new) and is_torch_file(legacy)
    assert not zipfile.is_zipfile(legacy)
