"""`companion export`: a clear error without `onnx`; with it, an ONNX file that gives the same depth."""

from __future__ import annotations

import json

import pytest

from companion import cli
from companion.commands import export
from companion.errors import ConfigError
from companion.enhance.models import PaperDepth


def test_missing_onnx_is_said_clearly(tmp_path, monkeypatch):
    real_have = export.have
    monkeypatch.setattr(export, "have", lambda m: False if m == "onnx" else real_have(m))
    out = tmp_path / "m.onnx"
    with pytest.raises(export.ExportError, match="'onnx' Python package"):
        export.export_onnx("paper-depth", PaperDepth().eval(), out, 64, 32)
    assert not out.exists()


def test_missing_onnx_through_the_cli_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(export, "have", lambda m: False)
    rc = cli.main(["export", "--model", "paper-depth", "--onnx", str(tmp_path / "m.onnx")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "onnx" in err[0]


def test_classical_models_do_not_export():
    with pytest.raises(ConfigError, match="only learned enhancers"):
        export.load_model("fill-guided")


def test_inputs_are_the_enhancers_inputs():
    x = export.example_inputs("ours", 64, 32)
    assert len(x) == len(export.INPUT_NAMES["ours"]) == 3
    assert all(tuple(t.shape) == (1, 1, 32, 64) for t in x)


def test_export_round_trip(tmp_path):
    """Export paper-depth (the `onnx` package comes with the dev/export extras) and check its depth."""
    out = tmp_path / "pd.onnx"
    report_path = tmp_path / "r.json"
    rc = cli.main(["export", "--model", "paper-depth", "--onnx", str(out), "--json", str(report_path)])
    assert rc == 0 and out.stat().st_size > 1000
    report = json.loads(report_path.read_text())
    assert report["ok"] and report["max_error_cm"] <= 1.0
    assert set(report["max_error_cm_by_frame"]) == {"check frame", "simple-world frame"}


def test_reference_evaluator_check(tmp_path, monkeypatch):
    """Without onnxruntime the check runs onnx's own reference evaluator at 1/4 size (the axes are dynamic)."""
    real_have = export.have
    monkeypatch.setattr(export, "have", lambda m: False if m == "onnxruntime" else real_have(m))
    arch, model, _ = export.load_model("paper-depth")
    path = export.export_onnx(arch, model, tmp_path / "pd.onnx", 256, 144)
    report = export.check_export(path, arch, model, 256, 144)
    assert report["checked_with"].startswith("onnx.reference")
    assert report["checked_size"] == "64x36"
    assert report["ok"]
    assert not (tmp_path / "pd.check.onnx").exists()
