"""What a run was made with: the code's version and commit, and the enhancer's model (run.json)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config

__all__ = ["software_version", "git_commit", "model_identity"]


def software_version() -> dict:
    """The versions of this code and of what it runs on, for run.json."""
    from .. import __version__
    out: dict[str, Any] = {"companion": __version__, "python": sys.version.split()[0]}
    try:
        import pymavlink
        out["pymavlink"] = getattr(pymavlink, "__version__", None)
    except ImportError:  # pragma: no cover - pymavlink is a dependency
        pass
    out["numpy"] = np.__version__
    out["git"] = git_commit()
    return out


def git_commit(root: Path = Path(__file__).resolve().parents[2]) -> str | None:
    """The checked-out commit of this code, read from .git directly (no subprocess; None on installs).

    ``.git`` is a folder in a plain clone and a file (``gitdir: PATH``) in a submodule or a
    ``git worktree``; a worktree keeps its HEAD in its own folder and the branches in the common one."""
    try:
        dot = root / ".git"
        git_dir = dot
        if dot.is_file():
            text = dot.read_text().strip()
            if not text.startswith("gitdir: "):
                return None
            git_dir = (root / text[8:]).resolve()               # an absolute PATH stays as it is
        common = git_dir
        if (git_dir / "commondir").is_file():
            common = (git_dir / (git_dir / "commondir").read_text().strip()).resolve()
        head = (git_dir / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        for folder in (git_dir, common):
            if (folder / ref).is_file():
                return (folder / ref).read_text().strip()
        for line in (common / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        return None
    return None


def model_identity(cfg: Config) -> dict:
    """Which enhancer and weights this configuration runs, read from the model manifest.

    Reads ``manifest.json`` directly (no torch import at start-up); the same resolution as
    ``companion.enhance.make_enhancer``: 'default' is the manifest's "default" entry.
    """
    e = cfg.enhancer
    folder = Path(e.weights_dir) if e.weights_dir else Path(__file__).resolve().parents[2] / "models"
    out: dict[str, Any] = {"name": e.name, "resolved": e.name, "file": None, "sha256": None}
    try:
        manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        out["error"] = f"no readable manifest in '{folder}': {exc}"
        return out
    if e.name == "default":
        out["resolved"] = manifest.get("default", "none")
    entry = (manifest.get("models") or {}).get(out["resolved"])
    if isinstance(entry, dict):
        out["file"] = str(folder / entry.get("file", ""))
        out["sha256"] = entry.get("sha256")
    return out
