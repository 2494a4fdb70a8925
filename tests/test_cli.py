"""The ``safe-tube`` console script: demo, GIF output, the benchmark entry and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from safe_tube_env.cli import main


def test_demo_drives_an_episode_and_reports_it(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["demo", "--scenario", "overtake", "--controller", "tube", "--steps", "30"])
    out = capsys.readouterr().out
    assert rc == 0, out  # 1 means a collision
    assert "overtake, tube MPC, noise paper, sensor model paper, seed 0: collision=False" in out
    speed = float(out.rsplit("mean speed ", 1)[1].split()[0])
    assert speed > 0.0


def test_demo_matched_sensor_model_and_gif(tmp_path: Path) -> None:
    gif = tmp_path / "demo.gif"
    args = ["demo", "--scenario", "curve", "--controller", "nominal", "--noise", "strong"]
    rc = main([*args, "--sensor", "matched", "--steps", "12", "--video", str(gif)])
    assert rc == 0
    with Image.open(gif) as im:
        assert getattr(im, "n_frames", 1) == 4  # every third of the 12 steps
        im.seek(0)
        frame = np.asarray(im.convert("RGB"))
    assert frame.ndim == 3 and frame.shape[2] == 3
    assert frame.max() > 0 and frame.std() > 1.0  # a drawn road, not a black frame


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["demo", "--scenario", "highway"], "overtake"),
        (["demo", "--controller", "pid"], "nominal"),
        (["demo", "--noise", "huge"], "extreme"),
        (["demo", "--sensor", "exact"], "matched"),
        (["demo", "--bogus"], "unrecognized arguments: --bogus"),
        (["bench", "nominal-vs-tube", "--controllers", "pid"], "tube-oracle"),
    ],
)
def test_bad_arguments_name_the_valid_choices(
    argv: list[str], named: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert named in capsys.readouterr().err


def test_bench_nominal_vs_tube_writes_its_records_and_table(tmp_path: Path) -> None:
    out = tmp_path / "nvt"
    argv = ["bench", "nominal-vs-tube", "--episodes", "1", "--workers", "1"]
    argv += ["--scenarios", "overtake", "--controllers", "nominal", "tube", "--max-steps", "8"]
    assert main([*argv, "--no-figures", "--out", str(out)]) == 0
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["controller"] for r in records) == ["nominal", "tube"]
    assert all(r["steps"] == 8 and r["seed"] == 1000 for r in records)
    table = (out / "results.md").read_text()
    assert "2 episodes" in table and "overtake" in table
