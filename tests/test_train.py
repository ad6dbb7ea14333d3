"""Training: a short run lowers the loss, is deterministic for a seed, resumes exactly, ships a card."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from companion.enhance.models import ARCHITECTURES
from companion.enhance.weights import read_manifest, sha256_file
from companion.errors import DataError, ModelError
from companion.commands.train import build_data, configure_parser, loss_fn, random_batch, train
from tests.conftest import need_set


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    """Two small TRAIN scenes and one TEST scene, linked (not copied) from the real set."""
    root = tmp_path_factory.mktemp("mb")
    for name in ("ArtL", "Teddy", "Piano"):
        (root / name).symlink_to(need_set("middlebury2014") / name, target_is_directory=True)
    return root


@pytest.fixture(scope="module")
def small_data(small_root):
    return build_data([str(small_root)], seed=0, per_scene=1, lux=(2.0, 5.0), val_share=0.2, log=lambda s: None)


def _args(root: Path, out: Path, **kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    configure_parser(p)
    argv = ["--model", kw.pop("model", "ours"), "--data", str(root), "--epochs", str(kw.pop("epochs", 2)),
            "--steps", "3", "--batch", "2", "--crop", "48x64", "--per-scene", "1", "--out", str(out),
            "--device", "cpu", "--threads", "1"]
    for k, v in kw.items():
        argv += [f"--{k}", str(v)]
    return p.parse_args(argv)


def test_test_scenes_are_never_used(small_data):
    train_d, val_d = small_data
    assert set(train_d.names) | set(val_d.names) == {"ArtL", "Teddy"}
    assert len(train_d.names) == 1 and len(val_d.names) == 1


def test_only_test_scenes_is_refused(tmp_path):
    (tmp_path / "Piano").symlink_to(need_set("middlebury2014") / "Piano", target_is_directory=True)
    with pytest.raises(DataError, match="only test scenes"):
        build_data([str(tmp_path)], 0, 1, (1.0, 2.0), 0.2, log=lambda s: None)


@pytest.mark.parametrize("arch", ["paper-depth", "paper-stereo", "ours"])
def test_a_tiny_training_run_lowers_the_loss(arch, small_data):
    train_d, _ = small_data
    torch.manual_seed(0)
    model = ARCHITECTURES[arch]()
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    batch = [torch.from_numpy(a) for a in random_batch(train_d, np.random.default_rng(0), 4, (64, 96))]
    first = float(loss_fn(arch, model, *batch).detach())
    for _ in range(25):
        loss = loss_fn(arch, model, *batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss_fn(arch, model, *batch).detach()) < 0.8 * first


def test_deterministic_resumable_and_shipped_with_card(small_root, tmp_path):
    a = train(_args(small_root, tmp_path / "a" / "ours.pt"), log=lambda s: None)
    # one epoch, then resume to two: the same file, byte for byte, as the uninterrupted run
    train(_args(small_root, tmp_path / "c" / "ours.pt", epochs=1), log=lambda s: None)
    c = train(_args(small_root, tmp_path / "c" / "ours.pt", resume=tmp_path / "c" / "ours.ckpt"), log=lambda s: None)
    sa = torch.load(tmp_path / "a" / "ours.pt", weights_only=True)["state_dict"]
    sc = torch.load(tmp_path / "c" / "ours.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(sa[k], sc[k]) for k in sa)
    assert len(c["history"]) == 2
    man = read_manifest(tmp_path / "a")
    assert man["models"]["ours"]["sha256"] == sha256_file(tmp_path / "a" / "ours.pt")
    card = (tmp_path / "a" / "ours.md").read_text()
    assert a["sha256"] in card and "seed 0" in card and "epochs: 2" in card
    json.dumps(a)                                            # the summary is plain JSON


def test_a_missing_checkpoint_is_refused_before_any_data_is_read(tmp_path):
    # --data names a folder that does not exist: were it read first, the error would name the data.
    with pytest.raises(ModelError, match=r"checkpoint '.*nothere\.ckpt' does not exist"):
        train(_args(tmp_path / "no-data", tmp_path / "ours.pt", resume=tmp_path / "nothere.ckpt"), log=lambda s: None)


def test_a_retrain_keeps_the_cards_hand_written_notes(small_root, tmp_path):
    out = tmp_path / "ours.pt"
    card = tmp_path / "ours.md"
    card.write_text("# Model card: `ours`\n\n- file: old, sha256 `stale`\n\n## Notes\n- trained on sim v2.\n- kept.\n")
    a = train(_args(small_root, out, epochs=1), log=lambda s: None)
    text = card.read_text()
    assert a["sha256"] in text and "`stale`" not in text          # the generated part is new
    assert text.endswith("\n## Notes\n- trained on sim v2.\n- kept.\n") and text.count("## Notes") == 1
