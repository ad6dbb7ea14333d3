"""``companion export --model NAME --onnx OUT``: a shipped learned enhancer as an ONNX file, checked.

The network exported is the batch-norm-folded float32 model (``companion.enhance.fast.fold_batchnorm``,
the same function exactly), at a fixed input size (``--resolution``, default 640x360), opset 17, with
the inputs ``models.to_inputs`` builds (``paper-depth``: depth_n; ``paper-stereo``: depth_n, left,
right; ``ours``: q, mask, grey) and the raw network outputs. Pre- and post-processing
(``to_inputs`` / ``to_depth``: normalisation, confidence) stay in Python; docs/performance.md says
how to reproduce them.

The check after writing: the exported file runs on a fixed synthetic check frame and on a simulated
frame, and its outputs go through the same ``to_depth`` as the PyTorch model's; the largest depth
difference must stay within ``fast.TOLERANCE_CM`` (1 cm). With ``onnxruntime`` installed it runs
there; without it, ``onnx.reference.ReferenceEvaluator`` (pure Python, part of ``onnx``) runs it at a
reduced size (exported a second time at 1/4 size for that check) and the report says so.

torch 2.13's exporters need the ``onnx`` package (the TorchScript exporter, used here) and also
``onnxscript`` (the default torch.export-based one). Neither ships with this project: without ``onnx``
the command stops with an error saying exactly that.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import warnings
from pathlib import Path

import numpy as np

from .errors import CompanionError, ConfigError, ModelError

OPSET = 17
INPUT_NAMES = {"paper-depth": ["depth_n"], "paper-stereo": ["depth_n", "left", "right"],
               "ours": ["q", "mask", "grey"]}
OUTPUT_NAMES = {"paper-depth": ["depth_n_out"], "paper-stereo": ["depth_n_out"],
                "ours": ["q_out", "confidence_logit", "keep"]}
RESOLUTIONS = {"640x360": (640, 360), "vga": (640, 480), "hd720": (1280, 720)}


class ExportError(CompanionError):
    """The model could not be exported or the exported file does not give the same depth."""


def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def load_model(name: str, weights_dir: str = ""):
    """(arch, torch model in eval mode, weights path) for a learned enhancer name ('default' resolves)."""
    from .config import EnhancerConfig
    from .enhance import LEARNED, default_name, weights_folder
    from .enhance.models import ARCHITECTURES
    from .enhance.weights import load_weights, read_manifest
    cfg = EnhancerConfig(weights_dir=weights_dir)
    arch = default_name(cfg) if name == "default" else name
    if arch not in LEARNED:
        raise ConfigError(f"--model {name!r}: only learned enhancers export ({', '.join(LEARNED)}); "
                          f"'{arch}' is classical")
    folder = weights_folder(cfg)
    entry = read_manifest(folder)["models"].get(arch)
    if entry is None:
        raise ModelError(f"'{folder / 'manifest.json'}' lists no weights for '{arch}'")
    model = ARCHITECTURES[arch]()
    load_weights(model, arch, folder / entry["file"], entry.get("sha256"))
    return arch, model.eval(), folder / entry["file"]


def example_inputs(arch: str, width: int, height: int, seed: int = 7):
    """Network inputs (torch tensors, through models.to_inputs) for the fixed synthetic check frame."""
    from .enhance import fast
    depth, left, right = fast.check_frame(height, width, seed)
    return fast.model_inputs(arch, depth, left, right)


def export_onnx(arch: str, model, out: Path, width: int, height: int) -> Path:
    """Write the folded float32 network to ``out`` (ONNX, opset 17, fixed size). Raises ExportError."""
    import torch
    from .enhance.fast import fold_batchnorm
    if not have("onnx"):
        raise ExportError("torch 2.13's ONNX exporter needs the 'onnx' Python package (and 'onnxscript' for "
                          "its default dynamo exporter), which is not installed in this environment: "
                          "install it (pip install onnx) to export; nothing was written")
    folded = fold_batchnorm(model).eval()
    inputs = tuple(t.clone() for t in example_inputs(arch, width, height))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)   # the TorchScript exporter: needs no onnxscript
            with torch.no_grad():
                torch.onnx.export(folded, inputs, str(out), dynamo=False, opset_version=OPSET,
                                  input_names=INPUT_NAMES[arch], output_names=OUTPUT_NAMES[arch],
                                  do_constant_folding=True)
    except Exception as exc:  # noqa: BLE001 - the exporter raises many kinds
        raise ExportError(f"exporting '{arch}' to '{out}' failed: {type(exc).__name__}: {exc}") from exc
    return out


def run_onnx(path: Path, arch: str, inputs) -> tuple[list[np.ndarray], str]:
    """Run the ONNX file on ``inputs`` (torch tensors); returns (outputs, what ran it)."""
    feeds = {n: t.detach().cpu().numpy().astype(np.float32) for n, t in zip(INPUT_NAMES[arch], inputs)}
    if have("onnxruntime"):
        import onnxruntime as ort
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return sess.run(None, feeds), f"onnxruntime {ort.__version__}"
    import onnx
    from onnx.reference import ReferenceEvaluator
    return ReferenceEvaluator(str(path)).run(None, feeds), f"onnx.reference (onnx {onnx.__version__})"


def check_export(path: Path, arch: str, model, width: int, height: int) -> dict:
    """Compare the ONNX file's depth with the PyTorch model's on the check frame and a simulated frame."""
    import onnx
    import torch
    from .bench import bench_intrinsics
    from .enhance import fast
    onnx.checker.check_model(str(path))
    runner = "onnxruntime" if have("onnxruntime") else "reference"
    check_path, w, h = path, width, height
    if runner == "reference":     # pure Python: check a 1/4-size export of the same weights
        w, h = max(32, width // 4), max(32, height // 4)
        check_path = export_onnx(arch, model, path.with_suffix(".check.onnx"), w, h)
    from sitl.simple_world import SimpleWorld
    world = SimpleWorld(bench_intrinsics(w, h))
    d_check, left, right = fast.check_frame(h, w)
    frames = {"check frame": d_check, "simple-world frame": world.camera_depth_m(1.0, 1)}
    worst, used, per_frame = 0.0, "", {}
    eager = fast.build_backend("eager", arch, model, torch.device("cpu"))
    for label, depth in frames.items():
        inputs = fast.model_inputs(arch, depth, left, right)
        ref = fast.depth_of(arch, eager(*inputs), inputs)
        outs, used = run_onnx(check_path, arch, inputs)
        outs_t = tuple(torch.from_numpy(np.asarray(o, np.float32)) for o in outs)
        got = fast.depth_of(arch, outs_t[0] if len(outs_t) == 1 else outs_t, inputs)
        per_frame[label] = fast.max_error_cm(ref, got)
        worst = max(worst, per_frame[label])
    if check_path != path:
        check_path.unlink(missing_ok=True)
    return {"onnx": str(path), "arch": arch, "checked_with": used, "checked_size": f"{w}x{h}",
            "max_error_cm": worst, "max_error_cm_by_frame": per_frame, "ok": worst <= fast.TOLERANCE_CM}


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Export a shipped learned enhancer (batch norm folded, float32, fixed size) to ONNX and "
                     "check that the file gives the same depth as the PyTorch model (within 1 cm).")
    p.add_argument("--model", required=True, help="paper-depth, paper-stereo, ours or default")
    p.add_argument("--onnx", required=True, metavar="OUT", help="the .onnx file to write")
    p.add_argument("--resolution", default="640x360", choices=list(RESOLUTIONS), help="input size (default 640x360)")
    p.add_argument("--weights-dir", default="", metavar="DIR", help="model weights folder (default: models/)")
    p.add_argument("--json", metavar="OUT", help="write the check's numbers to this JSON file")


def run(args) -> int:
    width, height = RESOLUTIONS[args.resolution]
    arch, model, weights = load_model(args.model, args.weights_dir)
    path = export_onnx(arch, model, Path(args.onnx), width, height)
    report = check_export(path, arch, model, width, height)
    report["weights"] = str(weights)
    print(f"wrote {path} ({path.stat().st_size} bytes): {arch} from {weights}, {width}x{height}, opset {OPSET}, "
          f"inputs {', '.join(INPUT_NAMES[arch])}")
    print(f"check ({report['checked_with']}, {report['checked_size']}): largest depth difference "
          f"{report['max_error_cm']:.4f} cm against the PyTorch model "
          f"({'within' if report['ok'] else 'OUTSIDE'} 1 cm)")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    if not report["ok"]:
        raise ExportError(f"'{path}' differs from the PyTorch model by {report['max_error_cm']:.3f} cm")
    return 0
