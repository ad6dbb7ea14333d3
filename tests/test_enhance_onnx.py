"""The learned enhancers on onnxruntime: the same depth as PyTorch, the shipped .onnx hash-checked,
and the daemon's enhancers without PyTorch at all (a subprocess where ``import torch`` fails)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
import torch

from companion.commands.bench import bench_intrinsics
from companion.config import EnhancerConfig
from companion.enhance import LEARNED, LearnedEnhancer, make_enhancer, rules
from companion.enhance.models import ARCHITECTURES, to_depth, to_inputs
from companion.enhance.onnx_runtime import OnnxEnhancer, providers_for
from sitl.training_views import ZED_640x360, sim_samples
from companion.enhance.weights import load_weights, read_manifest, sha256_file, shipped_dir
from companion.errors import ConfigError, ModelError
from companion.frame import DepthFrame

ROOT = Path(__file__).resolve().parents[1]
EAGER = EnhancerConfig(backend="eager")       # the fp32 PyTorch model as written: the reference
# ours keeps a measurement where its gate reaches rules.KEEP_MIN (0.5), else takes the context fill:
# a hard decision on a float. The two runtimes' gates differ by float rounding (measured: at most 1e-4),
# so where PyTorch's gate lies that close to 0.5 either side may win (seen: 0.4999983 vs 0.5000009 on
# the 320x180 check frame, 4.3 cm apart). Such pixels are left out of the comparison; all others must match.
GATE_EPS = 2e-4


def near_keep_threshold(ref: LearnedEnhancer, frame: DepthFrame) -> np.ndarray:
    """Pixels where PyTorch's ``ours`` gate is within GATE_EPS of the keep threshold (none for the others)."""
    if ref.name != "ours":
        return np.zeros(np.shape(frame.depth_m), bool)
    left, right = rules.frame_images(ref.name, frame)
    t = [None if a is None else torch.from_numpy(a)[None, None] for a in
         (np.ascontiguousarray(frame.depth_m, np.float32), left, right)]
    with torch.inference_mode():
        keep = ref.model(*to_inputs(ref.name, *t))[2][0, 0].numpy()
    return np.abs(keep - rules.KEEP_MIN) <= GATE_EPS


def assert_same_depth(a: np.ndarray, b: np.ndarray, near: np.ndarray) -> None:
    """Identical validity and depth within 1 cm, except at the (few) pixels ``near`` a keep threshold."""
    assert near.mean() < 1e-3, f"{near.sum()} pixels near the keep threshold"
    va, vb = np.isfinite(a) & ~near, np.isfinite(b) & ~near
    # Identical validity: the confidences differ by float rounding only, and no pixel here lies that
    # close to a confidence threshold (confidence_min or a band's).
    assert np.array_equal(va, vb), f"{a.shape}: {np.count_nonzero(va != vb)} pixels differ in validity"
    assert np.array_equal(np.isnan(a) & ~near, np.isnan(b) & ~near)
    assert va.sum() > 1000                                  # the comparison covers real output
    assert np.max(np.abs(a[va] - b[va])) <= 0.01


@pytest.fixture(scope="module")
def frames():
    """Real-ish inputs: simulated 3 lux stereo (SGBM depth with its holes and mismatches, noisy grey
    images) of room at 640x360 and park at 320x180, and the odd-sized synthetic check frame."""
    out = [s.frame for s in sim_samples("room", 2, (3.0, 3.0), 7, ZED_640x360)]
    out += [s.frame for s in sim_samples("park", 2, (3.0, 3.0), 11, bench_intrinsics(320, 180))]
    d, left, right = rules.check_frame(181, 321)
    out.append(DepthFrame(t_s=0.0, depth_m=d, intrinsics=bench_intrinsics(321, 181), left_grey=left,
                          right_grey=right))
    return out


@pytest.mark.parametrize("arch", LEARNED)
def test_onnxruntime_gives_pytorchs_depth(arch, frames):
    ref, onnx = LearnedEnhancer(arch, EAGER), make_enhancer(arch, EnhancerConfig(backend="onnx"))
    assert isinstance(onnx, OnnxEnhancer) and onnx.providers == ["CPUExecutionProvider"]
    sizes = set()
    for f in frames:
        a, b = ref.enhance(f), onnx.enhance(f)
        near = near_keep_threshold(ref, f)
        assert_same_depth(a.depth_m, b.depth_m, near)
        assert np.max(np.abs(a.confidence - b.confidence)[~near]) <= 1e-3
        sizes.add(f.depth_m.shape)
    assert sizes == {(360, 640), (180, 320), (181, 321)}


@pytest.mark.parametrize("arch", LEARNED)
def test_numpy_rules_are_the_torch_rules(arch):
    """rules.to_inputs_np / to_depth_np compute what models.to_inputs / to_depth do (one frame)."""
    d, left_u8, right_u8 = rules.check_frame(90, 160, seed=5)
    left, right = rules.grey_input(left_u8), rules.grey_input(right_u8)
    t = [None if a is None else torch.from_numpy(a)[None, None] for a in (d, left, right)]
    model = ARCHITECTURES[arch]()
    entry = read_manifest(shipped_dir())["models"][arch]
    load_weights(model, arch, shipped_dir() / entry["file"], entry["sha256"])
    with torch.inference_mode():
        x_t = to_inputs(arch, *t)
        out_t = model.eval()(*x_t)
        depth_t, conf_t = to_depth(arch, out_t, x_t)
    x_np = rules.to_inputs_np(arch, d, left, right)
    for a, b in zip(x_t, x_np):
        np.testing.assert_array_equal(a[0, 0].numpy(), b)
    outs = [o[0, 0].numpy() for o in (out_t if isinstance(out_t, tuple) else (out_t,))]
    depth_np, conf_np = rules.to_depth_np(arch, outs, x_np)
    np.testing.assert_array_equal(depth_t[0, 0].numpy(), depth_np)
    np.testing.assert_allclose(conf_t[0, 0].numpy(), conf_np, rtol=0, atol=1e-6)


def test_shipped_onnx_files_match_the_manifest():
    manifest = read_manifest(shipped_dir())["models"]
    for arch in LEARNED:
        entry = manifest[arch]
        assert entry["onnx"] == f"{arch}.onnx"
        assert sha256_file(shipped_dir() / entry["onnx"]) == entry["onnx_sha256"], arch


def _copy_models(tmp_path: Path) -> Path:
    folder = tmp_path / "models"
    shutil.copytree(shipped_dir(), folder, ignore=shutil.ignore_patterns("*.md"))
    return folder


def test_a_tampered_onnx_is_refused_naming_the_file(tmp_path):
    folder = _copy_models(tmp_path)
    path = folder / "ours.onnx"
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0x01                      # one bit of one weight
    path.write_bytes(bytes(blob))
    with pytest.raises(ModelError, match="sha256") as err:
        make_enhancer("ours", EnhancerConfig(weights_dir=str(folder), backend="onnx"))
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_an_unrecorded_onnx_is_not_run(tmp_path):
    """A retrain rewrites the manifest entry without 'onnx': the old .onnx then must not run."""
    folder = _copy_models(tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    del manifest["models"]["ours"]["onnx"], manifest["models"]["ours"]["onnx_sha256"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="records no ONNX file for 'ours'.*companion export --all --ship"):
        make_enhancer("ours", EnhancerConfig(weights_dir=str(folder), backend="onnx"))


def test_providers_by_device():
    cpu_only = ["AzureExecutionProvider", "CPUExecutionProvider"]
    jetson = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert providers_for("auto", cpu_only) == ["CPUExecutionProvider"]
    assert providers_for("cpu", jetson) == ["CPUExecutionProvider"]
    assert providers_for("auto", jetson) == jetson
    assert providers_for("cuda", jetson[1:]) == jetson[1:]
    with pytest.raises(ConfigError, match="onnxruntime-gpu"):
        providers_for("cuda", cpu_only)
    assert "CPUExecutionProvider" in onnxruntime.get_available_providers()


# Run in a fresh interpreter where ``import torch`` raises ImportError, as on an install without it.
NO_TORCH = "import sys; sys.modules['torch'] = None\n"


def _without_torch(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_TORCH + code], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})


def test_without_torch_the_learned_enhancers_run_on_onnxruntime(tmp_path):
    d, left, right = rules.check_frame(180, 320)
    np.savez(tmp_path / "f.npz", d=d, left=left, right=right)
    frame = DepthFrame(t_s=0.0, depth_m=d, intrinsics=bench_intrinsics(320, 180), left_grey=left, right_grey=right)
    ref = LearnedEnhancer("ours", EAGER)
    want, near = ref.enhance(frame).depth_m, near_keep_threshold(ref, frame)
    r = _without_torch(f"""
import numpy as np
from companion.commands.bench import bench_intrinsics
from companion.enhance import make_enhancer
from companion.frame import DepthFrame
z = np.load({str(tmp_path / 'f.npz')!r})
f = DepthFrame(t_s=0.0, depth_m=z['d'], intrinsics=bench_intrinsics(320, 180), left_grey=z['left'], right_grey=z['right'])
ours, consensus = make_enhancer('ours'), make_enhancer('consensus')
np.save({str(tmp_path / 'ours.npy')!r}, ours.enhance(f).depth_m)
print(type(ours).__name__, type(consensus).__name__, np.isfinite(consensus.enhance(f).depth_m).sum())
print('torch' in sys.modules and sys.modules['torch'] is not None)
""", tmp_path)
    assert r.returncode == 0, r.stderr
    names, torch_loaded = r.stdout.split("\n")[:2]
    assert names.split()[:2] == ["OnnxEnhancer", "Consensus"] and int(names.split()[2]) > 1000
    assert torch_loaded == "False"
    assert_same_depth(want, np.load(tmp_path / "ours.npy"), near)


def test_without_torch_a_missing_onnx_says_how_to_make_it(tmp_path):
    folder = _copy_models(tmp_path)
    (folder / "paper-depth.onnx").unlink()
    r = _without_torch(f"""
from companion.config import EnhancerConfig
from companion.enhance import make_enhancer
from companion.errors import ModelError
try:
    make_enhancer('paper-depth', EnhancerConfig(weights_dir={str(folder)!r}))
except ModelError as exc:
    print(exc)
""", tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1 and str(folder / "paper-depth.onnx") in lines[0]
    assert "companion export --all --ship" in lines[0] and "pip install 'companion[learned]'" in lines[0]


def test_without_torch_export_says_it_needs_pytorch_in_one_line(tmp_path):
    r = _without_torch("from companion import cli; sys.exit(cli.main(['export', '--all', '--ship']))", tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion export: error: needs PyTorch")
    assert "pip install 'companion[train]'" in lines[0]


def test_export_ship_records_the_onnx_the_enhancer_then_runs(tmp_path):
    from companion import cli
    folder = _copy_models(tmp_path)
    (folder / "paper-depth.onnx").unlink()
    rc = cli.main(["export", "--model", "paper-depth", "--ship", "--weights-dir", str(folder),
                   "--json", str(tmp_path / "r.json")])
    assert rc == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["ok"] and report["checked_sizes"] == ["640x360", "321x181"]
    entry = read_manifest(folder)["models"]["paper-depth"]
    assert entry["onnx"] == "paper-depth.onnx" and entry["onnx_sha256"] == sha256_file(folder / "paper-depth.onnx")
    # The export is deterministic: the shipped file is what this command writes.
    assert entry["onnx_sha256"] == read_manifest(shipped_dir())["models"]["paper-depth"]["onnx_sha256"]
    assert isinstance(make_enhancer("paper-depth", EnhancerConfig(weights_dir=str(folder), backend="onnx")),
                      OnnxEnhancer)


def test_export_all_needs_ship():
    from companion import cli
    assert cli.main(["export", "--all", "--onnx", "x.onnx"]) == 2


def test_set_num_threads_reaches_torch_and_new_onnxruntime_sessions():
    from companion.enhance import torch_opt
    before = torch.get_num_threads()
    try:
        torch_opt.set_num_threads(1)
        enh = make_enhancer("paper-depth", EnhancerConfig(backend="onnx"))
        assert torch.get_num_threads() == 1
        assert enh.session.get_session_options().intra_op_num_threads == 1
    finally:
        torch_opt.set_num_threads(0)
        torch.set_num_threads(before)
