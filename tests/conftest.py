"""Where the shared real data lies: ``../shared`` beside the repository (as in CI)."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
