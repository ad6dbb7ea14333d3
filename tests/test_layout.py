"""The package layout the architecture rests on (issue 39): the daemon's modules do not reach into the
simulator, and there is one stereo matcher."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The source registry builds the simulated source; the commands drive the simulator.
MAY_IMPORT_SITL = ("companion/sources/", "companion/commands/")


def _imported_modules(path: Path, root: Path = ROOT) -> set[str]:
    """Every module a file imports, at any level (function-level imports included); relative imports
    resolved against the file's package."""
    package = path.relative_to(root).parts[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = list(package[:len(package) - node.level + 1]) if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)   # from package import module
    return out


def test_no_daemon_module_imports_the_simulator():
    offenders = []
    for path in sorted((ROOT / "companion").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(MAY_IMPORT_SITL):
            continue
        bad = sorted(m for m in _imported_modules(path) if m == "sitl" or m.startswith("sitl."))
        if bad:
            offenders.append(f"{rel}: {', '.join(bad)}")
    assert not offenders, "modules the daemon may import reach into sitl:\n" + "\n".join(offenders)


def test_the_import_scan_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "companion" / "enhance"
    pkg.mkdir(parents=True)
    f = pkg / "x.py"
    f.write_text("import os\n\ndef f():\n    import sitl.camera\n    from sitl.lowlight import degrade_pair\n"
                 "    from ..stereo import match_depth\n")
    got = _imported_modules(f, tmp_path)
    assert {"os", "sitl.camera", "sitl.lowlight", "companion.stereo"} <= got


def test_one_stereo_matcher():
    assert not (ROOT / "sitl" / "stereo.py").exists()
    assert (ROOT / "companion" / "stereo.py").is_file()
