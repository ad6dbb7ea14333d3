"""``companion export --model NAME --onnx OUT``: a shipped learned enhancer as an ONNX file, checked.
``companion export --all --ship``: all three, written next to their .pt as ``models/<name>.onnx`` and
recorded in ``models/manifest.json`` (``onnx``, ``onnx_sha256``): the files the daemon runs with
onnxruntime where PyTorch is not installed (``companion/enhance/onnx_runtime.py``).

The network exported is the batch-norm-folded float32 model (``companion.enhance.fast.fold_batchnorm``,
the same function exactly), opset 17, height and width dynamic (traced at ``--resolution``, default
640x360), with the inputs ``models.to_inputs`` builds (``paper-depth``: depth_n; ``paper-stereo``:
depth_n, left, right; ``ours``: q, mask, grey) and the raw network outputs (``ours``: q_out,
confidence_logit, keep, q_context). Pre- and post-processing stay outside: ``models.to_inputs`` /
``to_depth`` with PyTorch, their numpy twins ``rules.to_inputs_np`` / ``to_depth_np`` without.

The check after writing: the exported file runs on a fixed synthetic check frame and on a simulated
frame, at the traced size and at a second, odd size (about half of it: the axes are dynamic), and its
outputs go through the same ``to_depth`` as the PyTorch model's; the largest depth difference must
stay within ``fast.TOLERANCE_CM`` (1 cm). ``ours`` decides per pixel whether to keep a measurement
(gate ``keep >= 0.5``): where the PyTorch gate lies within the two runtimes' largest gate difference of
0.5, float rounding may decide either way; such pixels are counted (``threshold_pixels``) and left out
of that maximum, and every other pixel must match. With ``onnxruntime`` installed it runs there;
without it, ``onnx.reference.ReferenceEvaluator`` (pure Python, part of ``onnx``) runs it at a reduced
size (1/4) and the report says so.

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

from ..errors import CompanionError, ConfigError

OPSET = 17
INPUT_NAMES = {"paper-depth": ["depth_n"], "paper-stereo": ["depth_n", "left", "right"],
               "ours": ["q", "mask", "grey"]}
OUTPUT_NAMES = {"paper-depth": ["depth_n_out"], "paper-stereo": ["depth_n_out"],
                "ours": ["q_out", "confidence_logit", "keep", "q_context"]}
RESOLUTIONS = {"640x360": (640, 360), "vga": (640, 480), "hd720": (1280, 720)}


class ExportError(CompanionError):
    """The model could not be exported or the exported file does not give the same depth."""


def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def load_model(name: str, weights_dir: str = ""):
    """(arch, torch model in eval mode, weights path) for a learned enhancer name ('default' resolves)."""
    from ..config import EnhancerConfig
    from ..enhance import LEARNED, default_name, weights_folder
    from ..enhance.models import ARCHITECTURES
    from ..enhance.weights import load_weights, model_entry
    cfg = EnhancerConfig(weights_dir=weights_dir)
    arch = default_name(cfg) if name == "default" else name
    if arch not in LEARNED:
        raise ConfigError(f"--model {name!r}: only learned enhancers export ({', '.join(LEARNED)}); "
                          f"'{arch}' is classical")
    folder = weights_folder(cfg)
    entry = model_entry(folder, arch)
    model = ARCHITECTURES[arch]()
    load_weights(model, arch, folder / entry["file"], entry.get("sha256"))
    return arch, model.eval(), folder / entry["file"]


def example_inputs(arch: str, width: int, height: int, seed: int = 7):
    """Network inputs (torch tensors, through models.to_inputs) for the fixed synthetic check frame."""
    from ..enhance import fast
    depth, left, right = fast.check_frame(height, width, seed)
    return fast.model_inputs(arch, depth, left, right)


def export_onnx(arch: str, model, out: Path, width: int, height: int) -> Path:
    """Write the folded float32 network to ``out`` (ONNX, opset 17, traced at width x height, height and
    width dynamic). Raises ExportError."""
    import torch
    from ..enhance.fast import fold_batchnorm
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
                                  dynamic_axes={n: {2: "height", 3: "width"}
                                                for n in INPUT_NAMES[arch] + OUTPUT_NAMES[arch]},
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


def compare(arch: str, ref_out, got_out, inputs) -> dict:
    """Depth from the PyTorch outputs ``ref_out`` vs from ``got_out`` (numpy), both through to_depth.

    ``max_error_cm`` over every pixel, except for ``ours`` those whose PyTorch gate lies within the
    largest gate difference of the keep threshold: float rounding decides those (``threshold_pixels``).
    """
    import torch
    from ..enhance import fast
    from ..enhance.rules import KEEP_MIN
    got_t = tuple(torch.from_numpy(np.asarray(o, np.float32)) for o in got_out)
    ref = fast.depth_of(arch, ref_out, inputs)
    got = fast.depth_of(arch, got_t[0] if len(got_t) == 1 else got_t, inputs)
    out = {"max_error_cm": fast.max_error_cm(ref, got), "threshold_pixels": 0}
    if arch == "ours":
        keep_ref, keep_got = ref_out[2][0, 0].numpy(), got_t[2][0, 0].numpy()
        gate_diff = float(np.abs(keep_ref - keep_got).max())
        near = np.abs(keep_ref - KEEP_MIN) <= gate_diff
        out.update(max_error_cm=fast.max_error_cm(ref[~near], got[~near]), gate_max_diff=gate_diff,
                   threshold_pixels=int(np.count_nonzero(near & ((keep_ref >= KEEP_MIN) != (keep_got >= KEEP_MIN)))))
    return out


def check_sizes(width: int, height: int, reduce: int = 1) -> list[tuple[int, int]]:
    """The sizes a check runs at: the traced size (/ ``reduce``) and a second, odd one about half of it."""
    w, h = max(32, width // reduce), max(32, height // reduce)
    return [(w, h), (w // 2 + 1, h // 2 + 1)]


def check_export(path: Path, arch: str, model, width: int, height: int) -> dict:
    """Compare the ONNX file's depth with the PyTorch model's on the check frame and a simulated frame,
    at two sizes (:func:`check_sizes`)."""
    import onnx
    import torch
    from sitl.simple_world import SimpleWorld
    from .bench import bench_intrinsics
    from ..enhance import fast
    onnx.checker.check_model(str(path))
    # onnx's reference evaluator is pure Python: it checks at 1/4 size (the axes are dynamic).
    sizes = check_sizes(width, height, 1 if have("onnxruntime") else 4)
    eager = fast.build_backend("eager", arch, model, torch.device("cpu"))
    worst, used, per_frame, near = 0.0, "", {}, 0
    for w, h in sizes:
        d_check, left, right = fast.check_frame(h, w)
        frames = {"check frame": d_check,
                  "simple-world frame": SimpleWorld(bench_intrinsics(w, h)).camera_depth_m(1.0, 1)}
        for label, depth in frames.items():
            inputs = fast.model_inputs(arch, depth, left, right)
            outs, used = run_onnx(path, arch, inputs)
            cmp = compare(arch, eager(*inputs), outs, inputs)
            per_frame[label] = max(per_frame.get(label, 0.0), cmp["max_error_cm"])
            worst, near = max(worst, cmp["max_error_cm"]), near + cmp["threshold_pixels"]
    return {"onnx": str(path), "arch": arch, "checked_with": used, "checked_size": "{}x{}".format(*sizes[0]),
            "checked_sizes": ["{}x{}".format(*wh) for wh in sizes], "max_error_cm": worst,
            "max_error_cm_by_frame": per_frame, "threshold_pixels": near, "ok": worst <= fast.TOLERANCE_CM}


def ship(arch: str, folder: Path, report: dict) -> None:
    """Record ``folder/<arch>.onnx`` and its sha256 in the manifest (the .onnx the daemon may run)."""
    from ..enhance.weights import read_manifest, sha256_file, write_manifest
    manifest = read_manifest(folder)
    entry = manifest["models"][arch]
    entry["onnx"] = Path(report["onnx"]).name
    entry["onnx_sha256"] = sha256_file(Path(report["onnx"]))
    write_manifest(folder, manifest)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Export a shipped learned enhancer (batch norm folded, float32, dynamic height and width) "
                     "to ONNX and check that the file gives the same depth as the PyTorch model (within 1 cm).")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", help="paper-depth, paper-stereo, ours or default")
    which.add_argument("--all", action="store_true", help="every learned enhancer (with --ship)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--onnx", metavar="OUT", help="the .onnx file to write")
    where.add_argument("--ship", action="store_true",
                       help="write <weights-dir>/<name>.onnx and record it and its sha256 in the manifest")
    p.add_argument("--resolution", default="640x360", choices=list(RESOLUTIONS),
                   help="size traced and checked (default 640x360; the file takes any size)")
    p.add_argument("--weights-dir", default="", metavar="DIR", help="model weights folder (default: models/)")
    p.add_argument("--json", metavar="OUT", help="write the check's numbers to this JSON file")


def run(args) -> int:
    from ..enhance import LEARNED
    from ..enhance.onnx_runtime import onnx_file
    from ..enhance.torch_opt import require_torch
    from ..enhance.weights import model_entry
    require_torch("export")
    if args.all and not args.ship:
        raise ConfigError("--all writes one file per model: give --ship, not --onnx")
    width, height = RESOLUTIONS[args.resolution]
    reports = []
    for name in (LEARNED if args.all else [args.model]):
        arch, model, weights = load_model(name, args.weights_dir)
        folder = weights.parent
        out = folder / onnx_file(arch, model_entry(folder, arch)) if args.ship else Path(args.onnx)
        path = export_onnx(arch, model, out, width, height)
        report = check_export(path, arch, model, width, height)
        report["weights"] = str(weights)
        reports.append(report)
        print(f"wrote {path} ({path.stat().st_size} bytes): {arch} from {weights}, traced at {width}x{height} "
              f"(height and width dynamic), opset {OPSET}, inputs {', '.join(INPUT_NAMES[arch])}")
        print(f"check ({report['checked_with']}, {', '.join(report['checked_sizes'])}): largest depth difference "
              f"{report['max_error_cm']:.4f} cm against the PyTorch model "
              f"({'within' if report['ok'] else 'OUTSIDE'} 1 cm)"
              + (f"; {report['threshold_pixels']} pixel(s) at the keep threshold" if arch == "ours" else ""))
        if not report["ok"]:
            raise ExportError(f"'{path}' differs from the PyTorch model by {report['max_error_cm']:.3f} cm")
        if args.ship:
            ship(arch, folder, report)
            print(f"recorded {path.name} and its sha256 in {folder / 'manifest.json'}")
    if args.json:
        Path(args.json).write_text(json.dumps(reports[0] if len(reports) == 1 else reports, indent=2) + "\n")
    return 0
