"""The package's layering: the import-linter contracts of ``pyproject.toml`` hold, they break when a
lower layer imports a higher one (checked on a temporary copy of the package), and the core math
modules import no gymnasium at run time."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The core math modules: below the shield, pure numpy/scipy/numba.
CORE = (
    "backup_envelope",
    "control",
    "dynamics",
    "geometry",
    "learning",
    "perception",
    "planning",
    "prediction",
    "road",
)
_LINT = (
    "import sys\n"
    "from importlinter.cli import lint_imports\n"
    "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True, no_logo=True))\n"
)
_NO_GYM = """
import importlib, sys

class Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("gymnasium", "highway_env", "stable_baselines3"):
            raise ImportError(f"blocked: {name}")
        return None

sys.meta_path.insert(0, Blocked())
for name in sys.argv[1:]:
    importlib.import_module("safe_tube_env." + name)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("gymnasium", "highway_env"))
print("loaded:", loaded)
sys.exit(1 if loaded else 0)
"""


def _env() -> dict[str, str]:
    """The environment of the subprocesses: the package comes from their working directory."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def _lint(project: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _LINT],
        cwd=project,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def _copy(tmp_path: Path) -> Path:
    """A copy of the package and of ``pyproject.toml`` (the contracts) under ``tmp_path``."""
    project = tmp_path / "project"
    shutil.copytree(
        ROOT / "safe_tube_env",
        project / "safe_tube_env",
        ignore=shutil.ignore_patterns("__pycache__"),
    )
    shutil.copy(ROOT / "pyproject.toml", project / "pyproject.toml")
    return project


def _add_module(project: Path, name: str, source: str) -> None:
    path = project / Path(*name.split(".")).with_suffix(".py")
    path.parent.mkdir(parents=True, exist_ok=True)
    init = path.parent / "__init__.py"
    if not init.exists():
        init.write_text('"""A package of the layering check."""\n')
    path.write_text(source)


def test_the_contracts_are_kept() -> None:
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 kept, 0 broken" in out.stdout


@pytest.mark.parametrize(
    ("module", "source", "kept"),
    [
        # a lower layer importing a higher one
        ("safe_tube_env.prediction.probe", "import safe_tube_env.planning\n", False),
        ("safe_tube_env.road.probe", "from safe_tube_env.prediction import predict\n", False),
        ("safe_tube_env.geometry.probe", "import safe_tube_env.dynamics\n", False),
        ("safe_tube_env.control.probe", "import safe_tube_env.planning\n", False),
        ("safe_tube_env.planning.probe", "import safe_tube_env.wrappers\n", False),
        # the core math importing gymnasium
        ("safe_tube_env.learning.probe", "import gymnasium\n", False),
        # the shield package, once it exists: above the core math, below the wrappers
        ("safe_tube_env.shield.probe", "import safe_tube_env.planning\n", True),
        ("safe_tube_env.shield.probe", "import safe_tube_env.wrappers\n", False),
        ("safe_tube_env.shield.probe", "import safe_tube_env.envs\n", False),
        ("safe_tube_env.wrappers.probe", "import safe_tube_env.shield.probe\n", True),
    ],
)
def test_the_contracts_break_on_an_upward_import(
    tmp_path: Path, module: str, source: str, kept: bool
) -> None:
    project = _copy(tmp_path)
    if module.startswith("safe_tube_env.wrappers.") and kept:
        _add_module(project, "safe_tube_env.shield.probe", "import safe_tube_env.planning\n")
    _add_module(project, module, source)
    out = _lint(project)
    if kept:
        assert out.returncode == 0, out.stdout + out.stderr
        assert "2 kept, 0 broken" in out.stdout
    else:
        assert out.returncode == 1, out.stdout + out.stderr
        assert "BROKEN" in out.stdout
        assert module in out.stdout  # the offending import is named


def _import_core(project: Path, modules: tuple[str, ...]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _NO_GYM, *modules],
        cwd=project,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_the_core_math_imports_no_gymnasium() -> None:
    out = _import_core(ROOT, CORE)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "loaded: []" in out.stdout


def test_the_gymnasium_check_sees_an_import(tmp_path: Path) -> None:
    project = _copy(tmp_path)
    _add_module(project, "safe_tube_env.geometry.probe", "import gymnasium\n")
    geometry_init = project / "safe_tube_env" / "geometry" / "__init__.py"
    probe = "from safe_tube_env.geometry import probe\n"
    geometry_init.write_text(geometry_init.read_text() + probe)
    out = _import_core(project, ("geometry",))
    assert out.returncode != 0
    assert "blocked: gymnasium" in out.stderr
