"""The ``safe-tube`` command line.

::

    safe-tube demo [--scenario intersection] [--controller tube] [--noise paper]
                   [--sensor paper|matched] [--video out.gif]
    safe-tube bench nominal-vs-tube [--episodes N] [--workers K] [--out DIR] [...]
                                    [--backend process|dask|ray] [--address ADDR]
    safe-tube bench highway-env [--seeds N] [--envs ...] [--policies ...] [--out DIR] [...]
    safe-tube bench commonroad [--seeds N] [--noise paper] [--out DIR] [...]

``--backend dask`` / ``--backend ray`` run the episodes on a Dask or Ray cluster (a local one of
``--workers`` processes, or the running cluster at ``--address``), with the same records as the
default process pool (``docs/distributed.md``). ``bench highway-env`` and ``bench commonroad``
run ``benchmarks/highway_env_shield.py`` and ``benchmarks/commonroad.py`` of the source
checkout (the benchmarks are not installed).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__all__ = ["main"]


def _demo(args: argparse.Namespace) -> int:
    import gymnasium as gym
    from tqdm import tqdm

    import safe_tube_env  # noqa: F401
    from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
    from safe_tube_env.envs.config import NOISE_PRESETS
    from safe_tube_env.wrappers import ShieldConfig, draw_certificate

    mode = "rgb_array" if args.video else None
    env = gym.make("SafeTube-v0", scenario=args.scenario, noise=args.noise, render_mode=mode)
    if args.sensor == "matched":  # the shield assumes the preset's perception bound
        config = ShieldConfig(sensor_accuracy=NOISE_PRESETS[args.noise].perception)
    else:  # the paper's sensor accuracy (ShieldConfig's default)
        config = ShieldConfig()
    agent_cls = TubeMPCAgent if args.controller == "tube" else NominalMPCAgent
    agent = agent_cls(env, config)
    obs, info = env.reset(seed=args.seed)
    frames: list[Any] = []
    min_gap, collision = float("inf"), False
    speeds = []
    bar = tqdm(range(args.steps), desc=f"{args.scenario} / {args.controller} MPC", unit="step")
    for k in bar:
        action, _ = agent.predict(obs)
        assert agent.last_result is not None
        if mode is not None:
            base: Any = env.unwrapped
            draw_certificate(base.overlay, agent.last_result)
        obs, _, term, trunc, info = env.step(action)
        min_gap = min(min_gap, float(info["min_gap"]))
        collision |= bool(info["collision"])
        speeds.append(float(info["true_state"][2]))
        bar.set_postfix(
            v=f"{speeds[-1]:.1f}", gap=f"{min_gap:.1f}", status=agent.last_result.status
        )
        if mode is not None and k % 3 == 0:
            frames.append(env.render())
        if term or trunc:
            break
    env.close()
    print(
        f"{args.scenario}, {args.controller} MPC, noise {args.noise}, sensor model "
        f"{args.sensor}, seed {args.seed}: "
        f"collision={collision}, min gap {min_gap:.2f} m, "
        f"mean speed {sum(speeds) / len(speeds):.2f} m/s"
    )
    if args.video and frames:
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(args.video, save_all=True, append_images=imgs[1:], duration=150, loop=0)
        print(f"wrote {args.video}")
    return 1 if collision else 0


def _bench_highway_env(argv: list[str]) -> int:
    """Run ``benchmarks/highway_env_shield.py`` of the source checkout with ``argv``."""
    import importlib.util

    import safe_tube_env

    script = Path(safe_tube_env.__file__).resolve().parents[1] / "benchmarks"
    script = script / "highway_env_shield.py"
    if not script.is_file():
        print(
            f"safe-tube bench highway-env needs the source checkout: {script} not found",
            file=sys.stderr,
        )
        return 2
    spec = importlib.util.spec_from_file_location("highway_env_shield_bench", script)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return int(mod.main(argv, prog="safe-tube bench highway-env"))


def _bench_commonroad(argv: list[str]) -> int:
    """Run ``benchmarks/commonroad.py`` of the source checkout (it reads the scenario files of
    ``tests/data/commonroad``, which only a checkout has)."""
    import importlib.util

    script = Path(__file__).resolve().parent.parent / "benchmarks" / "commonroad.py"
    if not script.is_file():
        raise SystemExit(
            f"safe-tube bench commonroad needs the source checkout: {script} does not exist"
        )
    spec = importlib.util.spec_from_file_location("safe_tube_bench_commonroad", script)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return int(module.main(argv, prog="safe-tube bench commonroad"))


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``safe-tube`` console script."""
    from safe_tube_env.envs.config import SCENARIOS

    ap = argparse.ArgumentParser(prog="safe-tube", description="Safe planning and control demos")
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="drive one episode with the nominal or tube MPC")
    d.add_argument("--scenario", default="intersection", choices=SCENARIOS)
    d.add_argument("--controller", default="tube", choices=("nominal", "tube"))
    d.add_argument("--noise", default="paper", choices=("none", "paper", "strong", "extreme"))
    d.add_argument(
        "--sensor",
        default="paper",
        choices=("paper", "matched"),
        help="the controller's sensor model: the paper's accuracy (default) or the --noise "
        "preset's perception bound (see benchmarks/sensor_model.py)",
    )
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--steps", type=int, default=400)
    d.add_argument("--video", type=Path, default=None, help="write an animated GIF here")
    b = sub.add_parser("bench", help="benchmarks")
    bsub = b.add_subparsers(dest="bench", required=True)
    bsub.add_parser(
        "nominal-vs-tube",
        help="nominal vs tube MPC on the paper's scenarios, on local processes, Dask or Ray "
        "(options: bench nominal-vs-tube -h)",
        add_help=False,
    )
    bsub.add_parser(
        "highway-env",
        help="HighwayEnvShield on highway-env's own envs (options: bench highway-env -h)",
        add_help=False,
    )
    bsub.add_parser(
        "commonroad",
        help="the stack and the shield on recorded CommonRoad traffic (bench commonroad -h)",
        add_help=False,
    )
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] == ["bench", "highway-env"]:
        return _bench_highway_env(argv[2:])
    if argv[:2] == ["bench", "commonroad"]:
        return _bench_commonroad(argv[2:])
    if argv[:2] == ["bench", "nominal-vs-tube"]:
        # the benchmark parses its own options (in order: `--episodes 3` is one option)
        from safe_tube_env.evaluation import main as nvt_main

        return nvt_main(argv[2:], prog="safe-tube bench nominal-vs-tube")
    args = ap.parse_args(argv)
    return _demo(args)


if __name__ == "__main__":
    sys.exit(main())
