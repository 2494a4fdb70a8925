"""``python -m safe_tube_env.evaluation``: the module runs as a script."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import safe_tube_env.evaluation as evaluation

ROOT = Path(__file__).resolve().parents[1]


def test_module_help_exits_zero_and_names_the_controllers_option() -> None:
    """``--help`` in a subprocess, on the sources of this checkout."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    out = subprocess.run(
        [sys.executable, "-m", "safe_tube_env.evaluation", "--help"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert out.stdout.startswith("usage:")
    assert "--controllers" in out.stdout


def test_main_block_is_the_last_statement() -> None:
    """Run as a script, ``main`` sees every module-level function (``--help`` exits before
    ``main`` uses any, so the subprocess test above alone would not notice a later one)."""
    source = Path(evaluation.__file__).read_text()
    body = ast.parse(source).body
    last = body[-1]
    assert isinstance(last, ast.If) and ast.unparse(last.test) == "__name__ == '__main__'"
    assert not any(
        isinstance(node, ast.If) and ast.unparse(node.test) == "__name__ == '__main__'"
        for node in body[:-1]
    )
