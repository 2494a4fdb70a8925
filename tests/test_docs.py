"""The API reference builds with Sphinx (autodoc + numpydoc) with warnings as errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_api_reference_builds_without_warnings(tmp_path: Path) -> None:
    """``make docs`` in a temporary folder: a docstring Sphinx cannot parse fails the test."""
    assert (DOCS / "conf.py").is_file() and (DOCS / "index.rst").is_file()
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-E", "-b", "html"]
    out = subprocess.run(
        [*cmd, str(DOCS), str(tmp_path / "html")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    page = (tmp_path / "html" / "api" / "wrappers.html").read_text()
    for name in ("TubeMPCShield", "ShieldConfig", "SafetyFilter"):
        assert name in page
