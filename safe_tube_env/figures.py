"""Paper-style figures of benchmark episodes: roads, cars fading over time, both egos, IRIS regions.

The figures of ``benchmarks/nominal_vs_tube.py`` follow the paper's: the roads are drawn with
their drivable area and lane markings, every car is a rectangle whose transparency fades from
the episode's start (faint) to its end (solid), the perceived ego (purple) is drawn beside the
true one (blue), the scenario's target car is red and the other cars grey, and the IRIS regions
of the shield are green polygons. The distance plot marks the scenario's own safe distance
(:attr:`~safe_tube_env.envs.scenarios.ScenarioSpec.safe_distance`).

An episode is traced by :func:`trace_episode`, which drives it with the same controllers as
:func:`safe_tube_env.evaluation.run_episode` and keeps, besides that record's ``trajectory``
fields (``t``, ``perceived``, ``true``, ``target``, ``dist_true``, ``dist_perceived``, ``v``,
``iris``), the headings of both egos, the other cars' footprints at every step and the time of
each IRIS region. The plotting functions take such a trace and the episode's
:class:`~safe_tube_env.envs.scenarios.ScenarioSpec` (:func:`scenario_of`).

Evaluation only: the traces hold the simulator's true states.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.shapes import rectangle_corners

FloatArray = NDArray[np.float64]

__all__ = [
    "COLORS",
    "draw_figures",
    "plot_distance",
    "plot_road",
    "plot_trajectory",
    "plot_velocity",
    "scenario_of",
    "trace_episode",
]

COLORS: dict[str, str] = {
    "true_ego": "#2a5ae6",
    "perceived_ego": "#9628c8",
    "target": "#dc2828",
    "car": "#606060",
    "iris": "#28be46",
    "road": "#d9d9d9",
    "marking": "#ffffff",
    "edge": "#303030",
}
"""Matplotlib colours, as the paper's figures and the env's renderer
(:data:`safe_tube_env.envs.rendering.COLORS`)."""

SAMPLE_EVERY = 20
"""Steps between two drawn footprints (1 s at the env's 0.05 s step)."""


# ----------------------------------------------------------------------------- tracing
def scenario_of(scenario: str, seed: int, noise: str = "paper") -> Any:
    """The :class:`~safe_tube_env.envs.scenarios.ScenarioSpec` of one episode (roads, cars).

    The scenario is drawn from the env's random generator at ``reset(seed=seed)``, so the spec
    of a recorded episode is recovered from its scenario name and seed alone.
    """
    import gymnasium as gym

    import safe_tube_env  # noqa: F401  (registers the envs)

    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    try:
        env.reset(seed=seed)
        return env.unwrapped.spec_scenario  # type: ignore[attr-defined]
    finally:
        env.close()


def _make_agent(env: Any, controller: str) -> Any:
    from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
    from safe_tube_env.evaluation import CONTROLLERS, oracle_heading_frame_table
    from safe_tube_env.wrappers import ShieldConfig

    if controller == "nominal":
        return NominalMPCAgent(env)
    if controller == "tube":
        return TubeMPCAgent(env)
    if controller == "tube-oracle":
        return TubeMPCAgent(env, ShieldConfig(oracle_W=oracle_heading_frame_table(env)))
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")


def trace_episode(
    scenario: str,
    controller: str,
    seed: int,
    max_steps: int,
    noise: str = "paper",
    iris_every: int = 40,
) -> dict[str, Any]:
    """Drive one episode and keep what the figures draw.

    Parameters
    ----------
    scenario : str
        One of the paper's scenarios (``"overtake"``, ``"intersection"``, ``"curve"``).
    controller : {"nominal", "tube", "tube-oracle"}
        As in :func:`safe_tube_env.evaluation.run_episode`.
    seed : int
        Episode seed.
    max_steps : int
        Step budget (0.05 s steps).
    noise : str
        Noise preset.
    iris_every : int
        Keep the IRIS region of every ``iris_every``-th step.

    Returns
    -------
    dict
        ``scenario``, ``controller``, ``seed``, ``noise``, ``collision``, ``offroad``,
        ``min_gap`` (m) and ``trajectory``: per step ``t`` (s), ``true`` and ``perceived`` ego
        poses ``[x, y, theta]`` (m, m, rad), ``v`` (true speed, m/s), ``target`` (true target
        position or None), ``dist_true`` and ``dist_perceived`` (m, centre distances to the
        target), ``cars`` (rows ``[x, y, theta, length, width, is_target]`` of the other cars);
        ``iris`` (vertex lists) with ``iris_t`` (s); ``ego_size`` ``[length, width]`` (m).
    """
    import gymnasium as gym

    import safe_tube_env  # noqa: F401  (registers the envs)
    from safe_tube_env.geometry import HPolytope

    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    base: Any = env.unwrapped
    obs, info = env.reset(seed=seed)
    agent = _make_agent(env, controller)
    traffic = base.true_traffic  # evaluation reads the simulator's truth
    flags = np.array([c.spec.is_target for c in traffic.cars], dtype=float)
    keys = ("t", "true", "perceived", "v", "target", "dist_true", "dist_perceived", "cars")
    tr: dict[str, list[Any]] = {k: [] for k in (*keys, "iris", "iris_t")}
    collision = offroad = False
    min_gap = float("inf")
    for k in range(max_steps):
        action, _ = agent.predict(obs)
        res = agent.last_result
        obs, _, term, trunc, info = env.step(action)
        xt, p = info["true_state"], info["perception"]
        states, sizes = traffic.states(), traffic.sizes()
        tr["t"].append(float(info["time"]))
        tr["true"].append([float(xt[0]), float(xt[1]), float(xt[3])])
        tr["perceived"].append([float(p.ego[0]), float(p.ego[1]), float(p.ego[3])])
        tr["v"].append(float(xt[2]))
        tgt = states[flags > 0, :2]
        tr["target"].append(tgt[0].tolist() if len(tgt) else None)
        tr["dist_true"].append(float(info["target_distance"]))
        dp = float("inf")
        if len(tgt) and p.obstacles:
            d = [float(np.hypot(*(o.state[:2] - p.ego[:2]))) for o in p.obstacles]
            dp = min(d, key=lambda v: abs(v - float(info["target_distance"])))
        tr["dist_perceived"].append(dp)
        rows = np.column_stack((states[:, [0, 1, 3]], sizes, flags)).reshape(-1, 6)
        tr["cars"].append(rows.tolist())
        if res is not None and k % iris_every == 0 and res.iris_A.size:
            try:
                tr["iris"].append(HPolytope(res.iris_A, res.iris_b).vertices().tolist())
                tr["iris_t"].append(float(info["time"]))
            except ValueError:  # an empty or unbounded region is not drawn
                pass
        min_gap = min(min_gap, float(info["min_gap"]))
        collision |= bool(info["collision"])
        offroad |= bool(info["offroad"])
        if term or trunc:
            break
    ego_size = [float(base.config.ego_length), float(base.config.ego_width)]
    env.close()
    return {
        "scenario": scenario,
        "controller": controller,
        "seed": seed,
        "noise": noise,
        "collision": collision,
        "offroad": offroad,
        "min_gap": min_gap,
        "ego_size": ego_size,
        "trajectory": tr,
    }


# ----------------------------------------------------------------------------- drawing
def plot_road(ax: Any, spec: Any, s_step: float = 1.0, extend: float = 50.0) -> None:
    """Draw every road of ``spec``: drivable area (with shoulders), lane edges and markings.

    Outer lane edges are solid lines, the boundaries between lanes dashed white markings; the
    paved shoulder beyond the outer edges is part of the grey drivable area. Each road is drawn
    ``extend`` m past both ends of its reference line (which continues straight there).
    """
    for rs in spec.roads:
        road = rs.road
        ref = road.reference
        s = np.arange(-extend, ref.length + extend + s_step, s_step)
        d_lo, d_hi = road.d_min, road.d_max
        xl, yl, _ = ref.frenet_to_cartesian(s, np.full_like(s, d_lo))
        xh, yh, _ = ref.frenet_to_cartesian(s, np.full_like(s, d_hi))
        ax.fill(
            np.concatenate((xl, xh[::-1])),
            np.concatenate((yl, yh[::-1])),
            color=COLORS["road"],
            zorder=0,
            lw=0,
        )
        half = 0.5 * road.lane_width
        bounds = sorted({round(o + sgn * half, 6) for o in road.lane_offsets for sgn in (-1, 1)})
        for i, d in enumerate(bounds):
            x, y, _ = ref.frenet_to_cartesian(s, np.full_like(s, d))
            outer = i in (0, len(bounds) - 1)
            if outer:
                ax.plot(x, y, color=COLORS["edge"], lw=1.0, zorder=1)
            else:
                ax.plot(x, y, color=COLORS["marking"], lw=1.0, ls=(0, (6, 6)), zorder=1)


def _rect(
    ax: Any, pose: Any, size: Any, color: str, alpha: float, z: int, fill: bool = True
) -> None:
    c = rectangle_corners(np.asarray(pose[:2]), float(pose[2]), float(size[0]), float(size[1]))
    if fill:
        ax.fill(c[:, 0], c[:, 1], facecolor=color, edgecolor=color, alpha=alpha, lw=0.6, zorder=z)
    else:  # an outline, so that a footprint under it stays visible
        cc = np.vstack((c, c[:1]))
        ax.plot(cc[:, 0], cc[:, 1], color=color, alpha=alpha, lw=1.1, zorder=z)


def _alphas(n: int, lo: float = 0.12, hi: float = 0.9) -> FloatArray:
    """Transparency of ``n`` footprints in time order: faint at the start, solid at the end."""
    return np.linspace(lo, hi, n) if n > 1 else np.full(n, hi)


def plot_trajectory(
    ax: Any,
    spec: Any,
    trace: dict[str, Any],
    every: int = SAMPLE_EVERY,
    margin: float = 12.0,
    near: float = 50.0,
) -> None:
    """One episode on its roads, in the paper's style (see the module docstring).

    Footprints are drawn every ``every`` steps: the true ego filled blue, the perceived ego as
    a purple outline over it, the target car red, other cars grey, each fading from faint (the
    start) to solid (the end). Cars are drawn at the steps where they are within ``near`` m of
    the ego; the view is the ego's path and those cars, ``margin`` m around.
    """
    tr = trace["trajectory"]
    plot_road(ax, spec)
    for poly in tr.get("iris", []):
        pv = np.asarray([*poly, poly[0]])
        ax.fill(pv[:, 0], pv[:, 1], color=COLORS["iris"], alpha=0.05, zorder=2, lw=0)
        ax.plot(pv[:, 0], pv[:, 1], color=COLORS["iris"], lw=0.8, alpha=0.7, zorder=2)
    T, P = np.asarray(tr["true"]), np.asarray(tr["perceived"])
    idx = np.arange(0, len(T), every)
    if len(T) and idx[-1] != len(T) - 1:
        idx = np.append(idx, len(T) - 1)
    al = _alphas(len(idx))
    size = trace.get("ego_size", [5.0, 2.0])
    pts: list[FloatArray] = [T[:, :2]] if len(T) else []
    for a, k in zip(al, idx, strict=True):
        for row in tr["cars"][k]:
            if np.hypot(row[0] - T[k, 0], row[1] - T[k, 1]) > near:
                continue
            color = COLORS["target"] if row[5] > 0 else COLORS["car"]
            _rect(ax, row[:3], row[3:5], color, float(a), 3)
            pts.append(np.asarray([row[:2]]))
        _rect(ax, T[k], size, COLORS["true_ego"], float(a), 4)
        _rect(ax, P[k], size, COLORS["perceived_ego"], min(1.0, float(a) + 0.1), 5, fill=False)
    if len(T):
        ax.plot(T[:, 0], T[:, 1], color=COLORS["true_ego"], lw=1.0, zorder=6)
        ax.plot(P[:, 0], P[:, 1], color=COLORS["perceived_ego"], lw=0.8, ls="--", zorder=6)
        allp = np.vstack(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        ax.set_xlim(lo[0] - margin, hi[0] + margin)
        ax.set_ylim(lo[1] - margin, hi[1] + margin)
    from matplotlib.patches import Patch

    handles = [
        Patch(color=COLORS["true_ego"], label="ego (true)"),
        Patch(color=COLORS["perceived_ego"], label="ego (perceived)"),
        Patch(color=COLORS["target"], label="target car"),
        Patch(color=COLORS["car"], label="other cars"),
        Patch(color=COLORS["iris"], alpha=0.4, label="IRIS regions"),
    ]
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.85)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_distance(ax: Any, spec: Any, traces: dict[str, dict[str, Any]]) -> None:
    """Perceived and actual centre distance to the target car, with the scenario's safe distance."""
    for name, trace in traces.items():
        tr = trace["trajectory"]
        (line,) = ax.plot(tr["t"], tr["dist_true"], label=f"{name}: actual")
        ax.plot(
            tr["t"], tr["dist_perceived"], "--", color=line.get_color(), label=f"{name}: perceived"
        )
    safe = float(spec.safe_distance)
    ax.axhline(safe, color="k", lw=1, ls=":", label=f"safe distance {safe:.1f} m")
    ax.set_ylim(0, 40)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance to target [m]")
    ax.legend(fontsize=8)


def plot_velocity(ax: Any, traces: dict[str, dict[str, Any]]) -> None:
    """True speed over time, one line per trace."""
    for name, trace in traces.items():
        tr = trace["trajectory"]
        ax.plot(tr["t"], tr["v"], label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("true speed [m/s]")
    ax.legend()


def draw_figures(
    out: Path, max_steps: int, gif: bool, seeds: dict[str, int] | None = None
) -> list[Path]:
    """Paper-style figures from one episode per scenario and controller (paper noise).

    For each of the paper's scenarios: ``trajectory_<scenario>.png`` (nominal MPC above, tube
    MPC below), ``velocity_<scenario>.png``; for the intersection also
    ``distance_intersection.png``; with ``gif`` an animated tube-MPC episode
    ``episode_<scenario>.gif`` (:func:`safe_tube_env.evaluation.record_gif`).

    Parameters
    ----------
    out : Path
        Output folder (created if missing).
    max_steps : int
        Step budget of each episode.
    gif : bool
        Also write the GIFs.
    seeds : dict, optional
        Scenario to the seed shown (default 0), e.g. the seed on which the nominal MPC came
        closest to a car (:func:`safe_tube_env.evaluation.closest_call_seeds`).

    Returns
    -------
    list of Path
        The files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safe_tube_env.evaluation import SCENARIOS, record_gif

    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    labels = {"nominal": "nominal MPC", "tube": "tube MPC"}
    for scen in SCENARIOS:
        seed = (seeds or {}).get(scen, 0)
        spec = scenario_of(scen, seed)
        traces = {labels[c]: trace_episode(scen, c, seed, max_steps) for c in labels}
        fig, axes = plt.subplots(2, 1, figsize=(11, 7.0))
        for ax, (name, trace) in zip(axes, traces.items(), strict=True):
            plot_trajectory(ax, spec, trace)
            ax.set_title(
                f"{scen} (seed {seed}), {name}: collision={trace['collision']}, "
                f"off-road={trace['offroad']}, min gap {trace['min_gap']:.2f} m",
                fontsize=9,
            )
        fig.tight_layout()
        f = out / f"trajectory_{scen}.png"
        fig.savefig(f, dpi=120)
        plt.close(fig)
        files.append(f)

        fig, ax = plt.subplots(figsize=(8, 3.5))
        plot_velocity(ax, traces)
        ax.set_title(f"{scen}: velocity profiles (paper noise, seed {seed})")
        fig.tight_layout()
        f = out / f"velocity_{scen}.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        files.append(f)

        if scen == "intersection":
            fig, ax = plt.subplots(figsize=(8, 3.5))
            plot_distance(ax, spec, traces)
            ax.set_title(
                f"intersection (seed {seed}): perceived and actual distance to the crossing car"
            )
            fig.tight_layout()
            f = out / "distance_intersection.png"
            fig.savefig(f, dpi=110)
            plt.close(fig)
            files.append(f)
        if gif:
            files.append(record_gif(scen, out / f"episode_{scen}.gif", max_steps, seed=seed))
    return files
