"""The report scripts under ``benchmarks/`` that only aggregate measured runs."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _summary(seed: int, ret: float, ref: float, same: float, **meta: object) -> dict[str, object]:
    goal = {
        "collisions": 0,
        "offroads": 0,
        "mean_return": ret,
        "reference_return": ref,
        "ratio": ret / ref,
        "same_seed_return": same,
        "same_seed_ratio": same / ref,
        "zero_collisions": True,
        "within_10pct": ret >= 0.9 * ref,
        "within_10pct_same_seeds": same >= 0.9 * ref,
    }
    return {
        "meta": {"train_seed": seed, "code": "abc", **meta},
        "train": {},
        "eval": {},
        "goals": {"ppo: trained with shield": goal},
    }


def test_seed_table_means_the_ratios_of_the_runs(tmp_path: Path) -> None:
    mod = _load("shield_rl_seeds")
    paths = []
    for seed, (ret, ref, same) in enumerate([(90.0, 100.0, 95.0), (120.0, 150.0, 130.0)]):
        p = tmp_path / f"s{seed}.json"
        p.write_text(json.dumps(_summary(seed, ret, ref, same)))
        paths.append(str(p))
    md = tmp_path / "seeds.md"
    assert mod.main([*paths, "--md", str(md)]) == 0
    text = md.read_text()
    mean_row = next(line for line in text.splitlines() if "mean over 2 seeds" in line)
    ratio, same_ratio = (float(x) for x in re.findall(r"\*\*(\d\.\d{3})\*\*", mean_row))
    assert ratio == pytest.approx((0.9 + 0.8) / 2, abs=5e-4)
    assert same_ratio == pytest.approx((0.95 + 130 / 150) / 2, abs=5e-4)
    assert "NOT met" in mean_row  # 0.85 < 0.9
    assert text.count("| ppo: trained with shield |") == 2


def test_seed_table_rejects_missing_or_foreign_files(tmp_path: Path) -> None:
    mod = _load("shield_rl_seeds")
    with pytest.raises(FileNotFoundError, match=r"run benchmarks/shield_rl\.py"):
        mod.main([str(tmp_path / "none.json")])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"meta": {}}))
    with pytest.raises(ValueError, match="missing goals"):
        mod.main([str(bad)])


def _write_runs(tmp_path: Path, metas: list[dict[str, object]]) -> list[str]:
    paths = []
    for seed, meta in enumerate(metas):
        s = _summary(seed, 90.0 + 10 * seed, 100.0, 95.0, **meta)
        p = tmp_path / f"m{seed}.json"
        p.write_text(json.dumps(s))
        paths.append(str(p))
    return paths


def test_seed_table_refuses_runs_with_different_budgets(tmp_path: Path) -> None:
    mod = _load("shield_rl_seeds")
    paths = _write_runs(tmp_path, [{"ppo_steps": 120_000}, {"ppo_steps": 60_000}])
    md = tmp_path / "seeds.md"
    with pytest.raises(ValueError, match=r"ppo_steps: 120000 .*60000"):
        mod.main([*paths, "--md", str(md)])
    assert not md.exists()  # nothing written for a refused set
    assert mod.main([*paths, "--md", str(md), "--allow-mixed"]) == 0
    assert "| 120k / ? |" in md.read_text() and "| 60k / ? |" in md.read_text()
    assert "**Mixed runs" in md.read_text() and "ppo_steps: 120000" in md.read_text()
    same = _write_runs(tmp_path, [{"ppo_steps": 120_000}, {"ppo_steps": 120_000}])
    assert mod.main([*same, "--md", str(md), "--allow-mixed"]) == 0
    assert "Mixed runs" not in md.read_text()  # the warning only when they differ


def test_seed_figure_is_drawn_from_the_ratios(tmp_path: Path) -> None:
    import matplotlib.image as mpimg

    mod = _load("shield_rl_seeds")
    paths = _write_runs(tmp_path, [{}, {}, {}])
    runs = [(Path(p), mod.load_summary(Path(p))) for p in paths]
    ratios = mod.agent_ratios(runs)
    assert ratios["ppo: trained with shield"]["ratio"] == pytest.approx([0.9, 1.0, 1.1])
    png = tmp_path / "seeds.png"
    assert mod.main([*paths, "--md", str(tmp_path / "s.md"), "--png", str(png)]) == 0
    img = mpimg.imread(png)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert "![ratios](seeds.png)" in (tmp_path / "s.md").read_text()
