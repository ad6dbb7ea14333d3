"""Weights: checked loading (missing, corrupt, other architecture) and the shipped models/."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from companion.config import EnhancerConfig
from companion.enhance import default_name, make_enhancer
from companion.enhance.models import ARCHITECTURES, LiteFill, PaperDepth, PaperStereo
from companion.enhance.weights import load_weights, read_manifest, save_weights, sha256_file, shipped_dir, write_manifest
from companion.errors import ModelError
from companion.frame import DepthFrame, Intrinsics


def _ship(folder, arch, model):
    sha = save_weights(model, arch, folder / f"{arch}.pt")
    write_manifest(folder, {"default": arch, "models": {arch: {"file": f"{arch}.pt", "sha256": sha, "arch": arch}}})
    return sha


def test_round_trip_through_make_enhancer(tmp_path):
    torch.manual_seed(3)
    m = PaperDepth()
    _ship(tmp_path, "paper-depth", m)
    enh = make_enhancer("default", EnhancerConfig(weights_dir=str(tmp_path), device="cpu"))
    assert enh.name == "paper-depth"
    for k, v in m.state_dict().items():
        assert torch.equal(enh.model.state_dict()[k].cpu(), v)


def test_wrong_sha_names_the_file(tmp_path):
    _ship(tmp_path, "ours", LiteFill())
    man = read_manifest(tmp_path)
    man["models"]["ours"]["sha256"] = "0" * 64
    write_manifest(tmp_path, man)
    with pytest.raises(ModelError, match=r"ours\.pt' has sha256 .* expects 0000"):
        make_enhancer("ours", EnhancerConfig(weights_dir=str(tmp_path)))


def test_weights_of_another_architecture_are_refused(tmp_path):
    sha = save_weights(PaperDepth(), "paper-depth", tmp_path / "x.pt")
    with pytest.raises(ModelError, match="holds architecture 'paper-depth', expected 'paper-stereo'"):
        load_weights(PaperStereo(), "paper-stereo", tmp_path / "x.pt", sha)
    # same label, other tensors (e.g. a wider variant saved under the same name)
    sha = save_weights(LiteFill(width=8), "ours", tmp_path / "y.pt")
    with pytest.raises(ModelError, match=r"y\.pt' do not fit the architecture: tensor .* shape"):
        load_weights(LiteFill(), "ours", tmp_path / "y.pt", sha)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ModelError, match=r"nothere\.pt' for 'ours' does not exist"):
        load_weights(LiteFill(), "ours", tmp_path / "nothere.pt", None)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ModelError, match=r"bad\.pt' cannot be read by torch"):
        load_weights(LiteFill(), "ours", bad, sha256_file(bad))
    with pytest.raises(ModelError, match="manifest.json' does not exist"):
        make_enhancer("ours", EnhancerConfig(weights_dir=str(tmp_path / "empty")))
    write_manifest(tmp_path, {"models": {}})
    with pytest.raises(ModelError, match="lists no weights for 'paper-stereo'"):
        make_enhancer("paper-stereo", EnhancerConfig(weights_dir=str(tmp_path)))


def test_shipped_models_match_their_manifest_and_cards():
    folder = shipped_dir()
    man = read_manifest(folder)
    assert set(man["models"]) == {"paper-depth", "paper-stereo", "ours"}
    assert default_name() == man["default"]
    for arch, entry in man["models"].items():
        path = folder / entry["file"]
        assert sha256_file(path) == entry["sha256"]
        assert path.stat().st_size < 1_000_000                     # small files
        card = (folder / f"{arch}.md").read_text()
        assert entry["sha256"] in card and "companion train" in card
        model = ARCHITECTURES[arch]()
        load_weights(model, arch, path, entry["sha256"])


def test_shipped_default_runs_on_a_frame():
    enh = make_enhancer("default", EnhancerConfig(device="cpu"))
    k = Intrinsics(251.4, 251.4, 319.5, 179.5, 640, 360, 0.12)
    rng = np.random.default_rng(0)
    depth = np.where(rng.random((360, 640)) < 0.3, 4.0, np.nan).astype(np.float32)
    grey = rng.integers(0, 255, (360, 640)).astype(np.uint8)
    out = enh.enhance(DepthFrame(0.0, depth, k, left_grey=grey, right_grey=grey))
    assert out.depth_m.shape == (360, 640) and out.depth_m.dtype == np.float32
    ok = np.isfinite(out.depth_m)
    assert ok.any() and np.allclose(out.depth_m[ok], 4.0, rtol=0.25)
