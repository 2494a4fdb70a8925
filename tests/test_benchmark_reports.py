"""The report scripts under ``benchmarks/`` that only aggregate measured runs."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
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


def _paired_returns(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shielded and reference returns sharing a seed difficulty ``z``; hard seeds are unsafe.

    ``s = 100 + 25 z + 10 e``, ``r = 120 + 25 z + 10 e'``, safe iff ``z + u > 0`` (all standard
    normal), so ``E[z | safe] = phi(0) / (sqrt(2) Phi(0)) = 1 / sqrt(pi)``: the true ratio is
    ``100 / (120 + 25 / sqrt(pi))`` and the true same-seed ratio
    ``(100 + 25 / sqrt(pi)) / (120 + 25 / sqrt(pi))``.
    """
    z = rng.standard_normal(n)
    s = 100.0 + 25.0 * z + 10.0 * rng.standard_normal(n)
    r = 120.0 + 25.0 * z + 10.0 * rng.standard_normal(n)
    safe = z + rng.standard_normal(n) > 0.0
    return s, r, safe


@pytest.mark.parametrize("same_seeds", [False, True])
def test_bootstrap_interval_covers_the_closed_form_ratio(same_seeds: bool) -> None:
    # Monte Carlo coverage against the closed form of _paired_returns. An unpaired resampling
    # ignores the shared z and covers ~100 % for the same-seed ratio; a wrong statistic (e.g.
    # the reference mean over all seeds) misses the truth.
    mod = _load("shield_rl_seeds")
    k = 25.0 / np.sqrt(np.pi)
    truth = (100.0 + (k if same_seeds else 0.0)) / (120.0 + k)
    rng = np.random.default_rng(7)
    trials, hits = 400, 0
    for t in range(trials):
        s, r, safe = _paired_returns(rng, 100)
        lo, hi = mod.interval(
            mod.bootstrap_ratios(s, r, safe, same_seeds=same_seeds, n_boot=400, seed=t)
        )
        hits += lo <= truth <= hi
    assert 0.89 <= hits / trials <= 0.985


def test_bootstrap_resamples_degenerate_and_bad_input() -> None:
    mod = _load("shield_rl_seeds")
    # constant returns: every resample gives the point ratio, except the resamples that drew
    # no safe reference seed (NaN), which have probability (2/5)^5 with 2 unsafe seeds of 5
    x = mod.bootstrap_ratios([90.0] * 5, [100.0] * 5, [True, False] * 2 + [True], same_seeds=False)
    assert np.allclose(x[np.isfinite(x)], 0.9)
    assert np.isnan(x).mean() == pytest.approx(0.4**5, abs=0.004)  # sd 0.001 at 10,000 draws
    assert mod.interval(x) == pytest.approx((0.9, 0.9))
    # no safe reference episode: no interval
    none = mod.bootstrap_ratios([1.0, 2.0], [1.0, 2.0], [False, False], same_seeds=True, n_boot=8)
    assert np.isnan(none).all() and np.isnan(mod.interval(none)).all()
    with pytest.raises(ValueError, match="same non-zero length"):
        mod.bootstrap_ratios([1.0, 2.0], [1.0], [True], same_seeds=False)
    with pytest.raises(ValueError, match=r"level must be in \(0, 1\)"):
        mod.interval(x, level=1.5)


def test_seed_table_shows_the_intervals_of_runs_with_episode_records(tmp_path: Path) -> None:
    mod = _load("shield_rl_seeds")
    rng = np.random.default_rng(3)
    paths = []
    for seed in range(2):
        s, r, safe = _paired_returns(rng, 100)
        ret, ref = float(s.mean()), float(r[safe].mean())
        summary = _summary(seed, ret, ref, float(s[safe].mean()))
        p = tmp_path / f"run{seed}.json"
        p.write_text(json.dumps(summary))
        d = tmp_path / f"run{seed}"
        d.mkdir()
        seeds = list(range(1000, 1100))
        for tag, mode, rets, unsafe in (
            ("ppo_unshielded", "bare", r, ~safe),
            ("ppo_shielded", "shield", s, np.zeros(100, bool)),
        ):
            rec = {
                "seeds": seeds,
                "returns": rets.tolist(),
                "collided": unsafe.tolist(),
                "offroad": [False] * 100,
            }
            (d / f"eval_{tag}__{mode}.json").write_text(json.dumps(rec))
        paths.append(str(p))
    md = tmp_path / "seeds.md"
    assert mod.main([*paths, "--md", str(md)]) == 0
    rows = [ln for ln in md.read_text().splitlines() if ln.startswith("| ppo: trained")]
    assert len(rows) == 2
    for row in rows:
        cells = [c.strip() for c in row.split("|")]
        ratio, (lo, hi) = float(cells[8]), map(float, re.findall(r"[\d.]+", cells[9]))
        same, (slo, shi) = float(cells[10]), map(float, re.findall(r"[\d.]+", cells[11]))
        assert lo < ratio < hi and slo < same < shi
        assert 0.02 < hi - lo < 0.4  # 100 episodes with sd ~27: a few per cent, not zero
    mean_row = next(ln for ln in md.read_text().splitlines() if "mean over 2 seeds" in ln)
    assert len(re.findall(r"\[\d\.\d\d, \d\.\d\d\]", mean_row)) == 2


def test_results_status_reads_the_fingerprint_and_date_of_each_kind_of_file(
    tmp_path: Path,
) -> None:
    mod = _load("results_status")
    jsonl = tmp_path / "episodes.jsonl"
    jsonl.write_text(
        "".join(json.dumps({"code": c}) + "\n" for c in ["a" * 12, "b" * 12, "b" * 12])
    )
    md = tmp_path / "x.md"
    md.write_text(
        "# T\n\nWritten on 2026-12-20 10:00 UTC by `python x` on package sources `"
        + "c" * 12
        + "`.\n"
    )
    fp_j, _, _ = mod.fingerprint_and_date(jsonl)
    fp_m, date_m, from_git = mod.fingerprint_and_date(md)
    assert fp_j == "b" * 12  # the sources most records were written on
    assert (fp_m, date_m, from_git) == ("c" * 12, "2026-12-20", False)
    results = (mod.Result("j", str(jsonl), "bench-all"), mod.Result("m", str(md), "bench-all"))
    table = mod.status_table(results, current="c" * 12)
    rows = [r for r in table.splitlines() if r.startswith("| j |") or r.startswith("| m |")]
    assert "older sources" in rows[0] and "current" in rows[1]
    missing = mod.status_table(
        (mod.Result("gone", str(tmp_path / "no.md"), "bench-all"),), "c" * 12
    )
    assert "**missing**" in missing


def test_provenance_line_names_the_date_command_and_sources() -> None:
    from safe_tube_env.evaluation import code_fingerprint
    from safe_tube_env.provenance import with_provenance

    # the script as the interpreter sees it: an absolute path into the clone's benchmarks/
    script = str(Path(__file__).resolve().parents[1] / "benchmarks" / "x.py")
    text = with_provenance("# Title\n\nbody\n", [script, "--n", "3"])
    head, blank, line, *rest = text.splitlines()
    assert head == "# Title" and blank == "" and rest[-1] == "body"
    assert re.fullmatch(
        r"Written on \d{4}-\d\d-\d\d \d\d:\d\d UTC by `python benchmarks/x.py --n 3` on package "
        rf"sources `{code_fingerprint()}`\.",
        line,
    )


def _failed_record(errors: list[list[float]], statuses: list[str]) -> dict[str, object]:
    n = len(statuses)
    return {
        "controller": "tube",
        "collision": True,
        "offroad": False,
        "trajectory": {
            "t": [0.05 * (k + 1) for k in range(n)],
            "status": statuses,
            "reason": [""] * n,
            "nearest_car": [[1.0, 0.0]] * n,
            "d_true": [0.0] * n,
            "d_perceived": [0.0] * n,
            "w_covered": [True] * n,
            "v": [10.0] * n,
            "ego_error": errors,
            "sensor_accuracy": [0.2, 0.2, 0.2, 0.1],
        },
    }


def test_trace_names_a_perception_error_beyond_the_sensor_bound() -> None:
    tf = _load("trace_failures")
    inside = [[0.1, -0.1, 0.05, 0.09]] * 40
    rec = _failed_record(inside, ["ok"] * 30 + ["infeasible"] * 10)
    f = tf.features(rec)
    assert f["beyond_sensor"] == 0
    assert tf.cause("tube", f).startswith("QP infeasible for the last 10 steps")
    # 3 steps of the last 2 s with the heading off by 0.165 rad (bound 0.1)
    beyond = inside[:30] + [[0.1, 0.0, 0.0, -0.165]] * 3 + inside[:7]
    f = tf.features(_failed_record(beyond, ["ok"] * 30 + ["infeasible"] * 10))
    assert f["beyond_sensor"] == 3
    assert f["worst_error"][3] == pytest.approx(0.165)
    text = tf.cause("tube", f)
    assert text.startswith("perception error beyond the shield's sensor bound on 3 of the 40 ")
    assert "heading 0.17 > 0.1" in text and "x " not in text
    # outside the 2 s window it does not count
    early = [[0.0, 0.0, 0.0, 0.3]] * 5 + inside[:35]
    f = tf.features(_failed_record(early + inside[:5], ["ok"] * 45))
    assert f["beyond_sensor"] == 0
