"""Paper-style figures and a GIF of the full-stack tube MPC agent on recorded CommonRoad traffic.

For each chosen scenario file of ``tests/data/commonroad/`` one episode is run with the
full-stack :class:`~safe_tube_env.agents.TubeMPCAgent` (the widened traffic model of the
CommonRoad benchmark, ``ShieldConfig(prediction=RECORDED_TRAFFIC_PREDICTION)``; seed 0, paper
noise) until it ends, and one PNG ``figure_<benchmark id>.png`` is drawn in the style of
:mod:`safe_tube_env.figures`:

(a) the map: every lanelet of the file near the episode (light grey; the corridor the env's
    off-road test uses slightly darker), the goal region when the goal has a position shape
    (its lanelets, dashed, when it names lanelets), the ego's true footprints (blue, fading from
    faint at the start to solid at the end), its perceived outline (purple) and the recorded road
    users within 60 m of the ego at the same sampled steps (grey; the one the ego touched red);
(b) the ego's true speed over time with the episode's reference speed;
(c) the true and the perceived footprint gap to the nearest road user over time (the paper's
    distance plot), with a vertical marker at a collision saying whether the ego was at fault.

The title names the file, the controller and the outcome; the footer the package sources
fingerprint (:func:`safe_tube_env.evaluation.code_fingerprint`) and the date. The data drawn
are written beside the figure (``trace_<benchmark id>.json``). One episode (by default the A9
motorway one, else the tutorial, else the first file) is also written as an animated GIF
``episode_<benchmark id>.gif`` (matplotlib frames every ``--gif-every`` steps, a window that
follows the ego, written with Pillow).

Evaluation only: the traces hold the simulator's true states.

Usage::

    python benchmarks/commonroad_figures.py
    python benchmarks/commonroad_figures.py --files ZAM_Tutorial-1_2_T-1.xml --max-steps 20 \\
        --out /tmp/crfig
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.patches import Circle as CirclePatch
from matplotlib.patches import Patch
from numpy.typing import NDArray

import safe_tube_env  # noqa: F401  (registers SafeTube-v0)
from safe_tube_env.agents import TubeMPCAgent
from safe_tube_env.envs.commonroad_scenario import RECORDED_TRAFFIC_PREDICTION
from safe_tube_env.evaluation import code_fingerprint
from safe_tube_env.figures import COLORS, _alphas, _rect
from safe_tube_env.geometry.shapes import polygon_distance_one_to_many, rectangle_corners
from safe_tube_env.road.commonroad import Circle, Rectangle
from safe_tube_env.shield import ShieldConfig

FloatArray = NDArray[np.float64]

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data" / "commonroad"
RESULTS = Path(__file__).resolve().parent / "results" / "commonroad"
FILES = ("DEU_A9-3_1_T-1.xml", "USA_US101-4_1_T-1.xml", "ZAM_Tutorial-1_2_T-1.xml")
GIF_PREFERENCE = ("DEU_A9-3_1_T-1.xml", "ZAM_Tutorial-1_2_T-1.xml")
CONTROLLER = "full-stack tube MPC agent"
NEAR = 60.0
"""Road users farther than this from the ego (centre to centre, m) are not drawn in (a)."""

MAP_COLORS: dict[str, str] = {
    "lanelet": "#ececec",
    "lanelet_edge": "#c8c8c8",
    "corridor": "#cfcfcf",
    "corridor_edge": "#a0a0a0",
    "goal": "#e69b00",
}
"""Colours of the map layers (the cars use :data:`safe_tube_env.figures.COLORS`)."""


# ----------------------------------------------------------------------------- tracing
def trace_commonroad(
    path: Path, seed: int = 0, noise: str = "paper", max_steps: int | None = None
) -> tuple[dict[str, Any], Any]:
    """Run the full-stack tube MPC agent on one CommonRoad file and keep what is drawn.

    Parameters
    ----------
    path : Path
        CommonRoad XML file.
    seed : int
        Episode (noise) seed.
    noise : str
        Noise preset of the env.
    max_steps : int, optional
        Step budget (0.05 s steps); ``None`` runs until the episode ends.

    Returns
    -------
    trace : dict
        JSON-ready: ``file``, ``benchmark_id``, ``controller``, ``seed``, ``noise``, ``dt`` (s),
        ``reference_speed`` (m/s), ``ego_size`` ``[length, width]`` (m), ``initial_position``
        (2,) m, the planning problem's, and per env step from the reset (index 0) on: ``t`` (s),
        ``true`` and ``perceived`` ego states ``[x, y, v, theta]`` (m, m, m/s, rad),
        ``gap_true`` (the env's ``min_gap``, m) and ``gap_perceived`` (footprint gap of the
        perceived ego to the nearest perceived road user, m; ``None`` when none is perceived),
        ``users`` (rows ``[x, y, theta, length, width, id]`` of the road users in the scene,
        true states). Outcome: ``collision``, ``at_fault``, ``offroad``, ``goal_reached``,
        ``goal_in_interval``, ``end_of_recording``, ``truncated`` (bool) and the times
        ``collision_t``, ``offroad_t``, ``goal_t`` (s or ``None``), ``collision_user`` (id of
        the road user the ego touched, or ``None``).
    episode : CommonRoadEpisode
        The env's episode (``unwrapped.commonroad``: map, corridor, goal).
    """
    env = gym.make("SafeTube-v0", scenario="commonroad", scenario_file=path, noise=noise)
    base: Any = env.unwrapped
    agent = TubeMPCAgent(env, config=ShieldConfig(prediction=RECORDED_TRAFFIC_PREDICTION))
    obs, info = env.reset(seed=seed)
    ep = base.commonroad
    traffic = base.true_traffic  # evaluation reads the simulator's truth
    ids = np.array([u.id for u in traffic.users], dtype=float)
    L, W = float(base.config.ego_length), float(base.config.ego_width)
    tr: dict[str, Any] = {
        "file": path.name,
        "benchmark_id": ep.scenario.benchmark_id,
        "controller": CONTROLLER,
        "seed": seed,
        "noise": noise,
        "dt": float(base.dt),
        "reference_speed": float(base.reference_speed),
        "ego_size": [L, W],
        "initial_position": np.asarray(
            ep.scenario.planning_problems[0].initial_state.position, dtype=float
        ).tolist(),
        "t": [],
        "true": [],
        "perceived": [],
        "gap_true": [],
        "gap_perceived": [],
        "users": [],
        "collision": False,
        "at_fault": False,
        "offroad": False,
        "goal_reached": False,
        "goal_in_interval": False,
        "end_of_recording": False,
        "truncated": False,
        "collision_t": None,
        "offroad_t": None,
        "goal_t": None,
        "collision_user": None,
    }

    def keep(info: dict[str, Any]) -> None:
        xt = np.asarray(info["true_state"], dtype=float)
        p = info["perception"]
        states, sizes = traffic.states(), traffic.sizes()
        present = traffic.present(traffic.n)
        tr["t"].append(float(info["time"]))
        tr["true"].append(xt.tolist())
        tr["perceived"].append(np.asarray(p.ego, dtype=float).tolist())
        tr["gap_true"].append(float(info["min_gap"]))
        gp: float | None = None
        if p.obstacles:
            ego_fp = rectangle_corners(p.ego[:2], float(p.ego[3]), L, W)
            fps = np.stack(
                [
                    rectangle_corners(o.state[:2], float(o.state[3]), o.length, o.width)
                    for o in p.obstacles
                ]
            )
            gp = float(np.min(polygon_distance_one_to_many(ego_fp, fps)))
        tr["gap_perceived"].append(gp)
        rows = np.column_stack((states[:, [0, 1, 3]], sizes, ids))[present]
        tr["users"].append(rows.tolist())
        if info["collision"] and tr["collision_user"] is None and len(rows):
            ego_fp = rectangle_corners(xt[:2], float(xt[3]), L, W)
            fps = np.stack([rectangle_corners(r[:2], r[2], r[3], r[4]) for r in rows])
            near = int(np.argmin(polygon_distance_one_to_many(ego_fp, fps)))
            tr["collision_user"] = int(rows[near, 5])

    keep(info)
    term = trunc = False
    step = 0
    while not (term or trunc):
        if max_steps is not None and step >= max_steps:
            tr["truncated"] = True
            break
        action, _ = agent.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        step += 1
        keep(info)
        t = float(info["time"])
        if info["collision"] and not tr["collision"]:
            tr["collision"], tr["collision_t"] = True, t
            tr["at_fault"] = bool(info.get("at_fault", False))
        if info["offroad"] and not tr["offroad"]:
            tr["offroad"], tr["offroad_t"] = True, t
        tr["goal_reached"] |= bool(info["goal_reached"])
        if info["goal_reached_in_interval"] and not tr["goal_in_interval"]:
            tr["goal_in_interval"], tr["goal_t"] = True, t
        tr["end_of_recording"] = bool(info.get("end_of_recording", False))
    if trunc and not term and not tr["end_of_recording"]:
        tr["truncated"] = True
    env.close()
    return tr, ep


def outcome(tr: dict[str, Any]) -> str:
    """One line: how the traced episode ended (collision and fault, off-road, goal, end)."""
    parts = []
    if tr["collision"]:
        fault = "ego at fault" if tr["at_fault"] else "not at fault"
        parts.append(f"collision at {tr['collision_t']:.2f} s ({fault})")
    if tr["offroad"]:
        parts.append(f"off-road at {tr['offroad_t']:.2f} s")
    if tr["goal_in_interval"]:
        parts.append(f"goal reached in its interval at {tr['goal_t']:.2f} s")
    elif tr["goal_reached"]:
        parts.append("goal conditions met (not in the time interval)")
    else:
        parts.append("goal not reached")
    if tr["end_of_recording"] and not tr["goal_in_interval"]:
        parts.append("end of recording")
    if tr["truncated"] and not (tr["collision"] or tr["offroad"]):
        parts.append(f"stopped after {len(tr['t']) - 1} steps")
    return ", ".join(parts)


# ----------------------------------------------------------------------------- drawing
def _lanelet_polys(
    ep: Any, lo: FloatArray, hi: FloatArray
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Outlines (k, 2) of the lanelets with a vertex in the box ``[lo, hi]`` (m).

    Returns the lanelets outside the corridor, then the corridor's (``road.lanelets``).
    """
    corridor = set(ep.road.lanelets)
    others: list[FloatArray] = []
    corr: list[FloatArray] = []
    for lid, ll in ep.scenario.lanelets.items():
        poly = ll.polygon
        if np.any(np.all((poly >= lo) & (poly <= hi), axis=1)):
            (corr if lid in corridor else others).append(poly)
    return others, corr


def draw_map(ax: Any, ep: Any, lo: FloatArray, hi: FloatArray) -> None:
    """Lanelets near the box ``[lo, hi]`` (m): light grey, the corridor darker, and the goal."""
    others, corr = _lanelet_polys(ep, lo, hi)
    for polys, kind, lw, z in ((others, "lanelet", 0.5, 0.0), (corr, "corridor", 0.6, 0.5)):
        ax.add_collection(
            PolyCollection(
                polys,
                facecolors=MAP_COLORS[kind],
                edgecolors=MAP_COLORS[f"{kind}_edge"],
                linewidths=lw,
                zorder=z,
            )
        )
    goal = ep.goal
    for shape in goal.position_shapes:
        if isinstance(shape, Circle):
            ax.add_patch(
                CirclePatch(
                    tuple(shape.center),
                    shape.radius,
                    facecolor=MAP_COLORS["goal"],
                    alpha=0.35,
                    edgecolor=MAP_COLORS["goal"],
                    hatch="//",
                    zorder=1,
                )
            )
            continue
        v = shape.vertices() if isinstance(shape, Rectangle) else np.asarray(shape.vertices)
        ax.fill(
            v[:, 0],
            v[:, 1],
            facecolor=MAP_COLORS["goal"],
            alpha=0.35,
            edgecolor=MAP_COLORS["goal"],
            hatch="//",
            lw=1.0,
            zorder=1,
        )
    for lid in goal.position_lanelets:
        poly = ep.scenario.lanelets[lid].polygon
        pc = np.vstack((poly, poly[:1]))
        ax.plot(pc[:, 0], pc[:, 1], color=MAP_COLORS["goal"], lw=1.2, ls="--", zorder=1)


def _goal_points(ep: Any) -> list[FloatArray]:
    pts: list[FloatArray] = []
    for shape in ep.goal.position_shapes:
        if isinstance(shape, Circle):
            pts.append(np.asarray(shape.center) + shape.radius * np.array([[-1, -1], [1, 1]]))
        elif isinstance(shape, Rectangle):
            pts.append(shape.vertices())
        else:
            pts.append(np.asarray(shape.vertices))
    return pts


def sample_steps(n: int, every: int) -> NDArray[np.int64]:
    """Indices ``0, every, 2 every, ...`` of ``n`` traced steps, with the last one, shape (k,)."""
    idx = np.arange(0, n, every)
    if n and idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


WIDE_ASPECT = 1.8
"""A view at least this wide (width / height) puts panel (a) above (b) and (c), else beside."""


def map_view(
    ep: Any, tr: dict[str, Any], margin: float = 12.0
) -> tuple[FloatArray, FloatArray, bool]:
    """View box of panel (a): the ego's path and the goal region, ``margin`` m around.

    The box is then widened (or heightened) to the panel's shape, 2.8 : 1 above the other two
    panels, 1 : 1 beside them; road users outside it are clipped.

    Returns
    -------
    lo, hi : ndarray, shape (2,)
        Lower left and upper right corners, m.
    wide : bool
        Whether the map goes above the other panels (width / height >= :data:`WIDE_ASPECT`).
    """
    pts = np.vstack([np.asarray(tr["true"])[:, :2], *_goal_points(ep)])
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    w, h = hi - lo
    wide = bool(w / h >= WIDE_ASPECT)
    target = 2.8 if wide else 1.0
    mid = 0.5 * (lo + hi)
    if w / h < target:
        w = h * target
    else:
        h = w / target
    half = 0.5 * np.array([w, h])
    return mid - half, mid + half, wide


def plot_map_panel(ax: Any, ep: Any, tr: dict[str, Any], every: int) -> None:
    """Panel (a): map, goal, fading true ego footprints, perceived outlines, nearby road users."""
    T, P = np.asarray(tr["true"]), np.asarray(tr["perceived"])
    idx = sample_steps(len(T), every)
    al = _alphas(len(idx))
    size = tr["ego_size"]
    hit = tr["collision_user"]
    lo, hi, _ = map_view(ep, tr)
    labels: dict[int, FloatArray] = {}
    for a, k in zip(al, idx, strict=True):
        for row in tr["users"][k]:
            if math.hypot(row[0] - T[k, 0], row[1] - T[k, 1]) > NEAR:
                continue
            color = COLORS["target"] if hit is not None and int(row[5]) == hit else COLORS["car"]
            _rect(ax, row[:3], row[3:5], color, float(a), 3)
            labels[int(row[5])] = np.asarray(row[:2])
        _rect(ax, T[k, [0, 1, 3]], size, COLORS["true_ego"], float(a), 4)
        _rect(
            ax,
            P[k, [0, 1, 3]],
            size,
            COLORS["perceived_ego"],
            min(1.0, float(a) + 0.1),
            5,
            fill=False,
        )
    for uid, xy in labels.items():  # where each user was at the last sampled step it was near
        if np.all((xy >= lo) & (xy <= hi)):
            ax.annotate(
                str(uid),
                xy,
                fontsize=6,
                color="#202020",
                ha="center",
                va="center",
                zorder=7,
                annotation_clip=True,
            )
    ax.plot(T[:, 0], T[:, 1], color=COLORS["true_ego"], lw=1.0, zorder=6)
    ax.plot(P[:, 0], P[:, 1], color=COLORS["perceived_ego"], lw=0.8, ls="--", zorder=6)
    draw_map(ax, ep, lo - 30.0, hi + 30.0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    handles = [
        Patch(color=COLORS["true_ego"], label="ego (true)"),
        Patch(edgecolor=COLORS["perceived_ego"], facecolor="none", label="ego (perceived)"),
        Patch(color=COLORS["car"], label=f"recorded road users (< {NEAR:.0f} m)"),
        Patch(color=COLORS["target"], label="road user touched"),
        Patch(
            facecolor=MAP_COLORS["corridor"],
            edgecolor=MAP_COLORS["corridor_edge"],
            label="corridor lanelets",
        ),
        Patch(
            facecolor=MAP_COLORS["lanelet"],
            edgecolor=MAP_COLORS["lanelet_edge"],
            label="other lanelets",
        ),
        Patch(facecolor=MAP_COLORS["goal"], alpha=0.4, hatch="//", label="goal region"),
    ]
    ax.legend(handles=handles, loc="upper left", fontsize=6.5, framealpha=0.85, ncol=2)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _event_markers(ax: Any, tr: dict[str, Any], legend: bool) -> None:
    if tr["collision"]:
        fault = "ego at fault" if tr["at_fault"] else "not at fault"
        ax.axvline(
            tr["collision_t"],
            color=COLORS["target"],
            lw=1.2,
            label=f"collision ({fault})" if legend else None,
        )
    if tr["offroad"]:
        ax.axvline(
            tr["offroad_t"], color="k", lw=1.0, ls="-.", label="off-road" if legend else None
        )
    if tr["goal_in_interval"]:
        ax.axvline(
            tr["goal_t"],
            color=MAP_COLORS["goal"],
            lw=1.2,
            ls="--",
            label="goal reached" if legend else None,
        )


def plot_speed_panel(ax: Any, tr: dict[str, Any]) -> None:
    """Panel (b): true (and, dashed, perceived) ego speed over time and the reference speed."""
    t = np.asarray(tr["t"])
    ax.plot(t, np.asarray(tr["true"])[:, 2], color=COLORS["true_ego"], label="true speed")
    ax.plot(
        t,
        np.asarray(tr["perceived"])[:, 2],
        color=COLORS["perceived_ego"],
        lw=0.8,
        ls="--",
        label="perceived speed",
    )
    v_ref = tr["reference_speed"]
    ax.axhline(v_ref, color="k", lw=1, ls=":", label=f"reference speed {v_ref:.1f} m/s")
    _event_markers(ax, tr, legend=False)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("ego speed [m/s]")
    ax.legend(fontsize=7)


def plot_gap_panel(ax: Any, tr: dict[str, Any], cap: float = 60.0) -> None:
    """Panel (c): true and perceived footprint gap to the nearest road user, with the events."""
    t = np.asarray(tr["t"])
    g_true = np.asarray(tr["gap_true"], dtype=float)
    g_perc = np.asarray([np.nan if g is None else g for g in tr["gap_perceived"]], dtype=float)
    g_true[~np.isfinite(g_true)] = np.nan
    ax.plot(t, g_true, color=COLORS["true_ego"], label="actual")
    ax.plot(t, g_perc, "--", color=COLORS["perceived_ego"], label="perceived")
    _event_markers(ax, tr, legend=True)
    finite = np.concatenate((g_true[np.isfinite(g_true)], g_perc[np.isfinite(g_perc)]))
    top = min(cap, 1.1 * float(finite.max())) if finite.size else cap
    ax.set_ylim(0.0, max(top, 1.0))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("gap to nearest road user [m]")
    ax.legend(fontsize=7)


def _footer(tr: dict[str, Any]) -> str:
    return (
        f"seed {tr['seed']}, noise {tr['noise']}, ShieldConfig(prediction="
        f"RECORDED_TRAFFIC_PREDICTION); code {code_fingerprint()} "
        f"(safe_tube_env.evaluation.code_fingerprint()), {datetime.date.today().isoformat()}"
    )


def draw_figure(ep: Any, tr: dict[str, Any], path: Path, every: int) -> Path:
    """Write the three-panel PNG of one traced episode (see the module docstring)."""
    _, _, wide = map_view(ep, tr)
    fig = plt.figure(figsize=(12, 8.2))
    if wide:  # the map above, speed and gap below
        gs = fig.add_gridspec(2, 2, height_ratios=(1.35, 1.0))
        ax_map, ax_v, ax_g = (fig.add_subplot(g) for g in (gs[0, :], gs[1, 0], gs[1, 1]))
    else:  # the map on the left, speed and gap stacked on the right
        gs = fig.add_gridspec(2, 2, width_ratios=(1.15, 1.0))
        ax_map, ax_v, ax_g = (fig.add_subplot(g) for g in (gs[:, 0], gs[0, 1], gs[1, 1]))
    plot_map_panel(ax_map, ep, tr, every)
    ax_map.set_title(
        f"(a) map, footprints every {every * tr['dt']:.2f} s (faint: start, solid: end)",
        fontsize=9,
    )
    plot_speed_panel(ax_v, tr)
    ax_v.set_title("(b) ego speed", fontsize=9)
    plot_gap_panel(ax_g, tr)
    ax_g.set_title("(c) footprint gap to the nearest road user", fontsize=9)
    fig.suptitle(
        f"{tr['benchmark_id']} ({tr['file']}), {tr['controller']}: {outcome(tr)}", fontsize=10
    )
    fig.text(0.5, 0.005, _footer(tr), ha="center", va="bottom", fontsize=7, color="#404040")
    fig.tight_layout(rect=(0.0, 0.02, 1.0, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_gif(
    ep: Any,
    tr: dict[str, Any],
    path: Path,
    every: int = 3,
    window: tuple[float, float] = (90.0, 36.0),
    size_px: tuple[int, int] = (720, 300),
) -> Path:
    """Animated GIF of one traced episode, a window following the ego (matplotlib + Pillow).

    Parameters
    ----------
    ep : CommonRoadEpisode
        The episode (map and goal).
    tr : dict
        Its trace (:func:`trace_commonroad`).
    path : Path
        Output file.
    every : int
        Env steps between two frames (the GIF plays in real time).
    window : tuple of 2 floats
        View width and height, m; the window's centre is 15 m ahead of the ego along x.
    size_px : tuple of 2 ints
        Frame size in pixels.

    Returns
    -------
    Path
        ``path``.
    """
    from PIL import Image

    T, P = np.asarray(tr["true"]), np.asarray(tr["perceived"])
    size = tr["ego_size"]
    dpi = 100
    fig, ax = plt.subplots(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi)
    pad = np.array(window)
    lo_all, hi_all = T[:, :2].min(axis=0) - pad, T[:, :2].max(axis=0) + pad
    frames: list[Image.Image] = []
    hit = tr["collision_user"]
    for k in sample_steps(len(T), every):
        ax.cla()
        draw_map(ax, ep, lo_all, hi_all)
        cx = T[k, 0] + 15.0 * math.cos(T[k, 3])
        cy = T[k, 1] + 15.0 * math.sin(T[k, 3])
        for row in tr["users"][k]:
            color = COLORS["target"] if hit is not None and int(row[5]) == hit else COLORS["car"]
            _rect(ax, row[:3], row[3:5], color, 0.9, 3)
        ax.plot(T[: k + 1, 0], T[: k + 1, 1], color=COLORS["true_ego"], lw=1.0, zorder=6)
        _rect(ax, T[k, [0, 1, 3]], size, COLORS["true_ego"], 0.9, 4)
        _rect(ax, P[k, [0, 1, 3]], size, COLORS["perceived_ego"], 1.0, 5, fill=False)
        ax.set_xlim(cx - window[0] / 2, cx + window[0] / 2)
        ax.set_ylim(cy - window[1] / 2, cy + window[1] / 2)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xticks([])
        ax.set_yticks([])
        events = []
        if tr["collision"] and tr["t"][k] >= tr["collision_t"] - 1e-9:
            events.append("collision" + (" (ego at fault)" if tr["at_fault"] else ""))
        if tr["offroad"] and tr["t"][k] >= tr["offroad_t"] - 1e-9:
            events.append("off-road")
        gap = tr["gap_true"][k]
        ax.set_title(
            f"{tr['benchmark_id']}  t = {tr['t'][k]:.2f} s  v = {T[k, 2]:.1f} m/s  "
            f"gap {gap:.1f} m  {'  '.join(events)}",
            fontsize=8,
        )
        ax.text(
            0.005, 0.01, "blue: ego (true), purple outline: perceived ego, grey: recorded road "
            "users, red: the one touched; dark grey: corridor lanelets",
            transform=ax.transAxes, fontsize=6, color="#303030", va="bottom",
        )  # fmt: skip
        fig.tight_layout(pad=0.3)
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
        img = Image.fromarray(rgba[..., :3].copy())
        frames.append(img.quantize(colors=64, method=Image.Quantize.MEDIANCUT))
    plt.close(fig)
    duration = round(1000.0 * every * tr["dt"])
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration, loop=0)
    return path


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    """Trace the chosen files and write the figures, the traces and the GIF."""
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Writes figure_<id>.png, trace_<id>.json per file and episode_<id>.gif.",
    )
    ap.add_argument("--out", type=Path, default=RESULTS, help=f"output folder (default {RESULTS})")
    ap.add_argument(
        "--files",
        nargs="+",
        default=list(FILES),
        help="scenario file names in tests/data/commonroad/ (default: A9, US-101, tutorial)",
    )
    ap.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="stop each episode after this many 0.05 s steps (default: run it to its end)",
    )
    ap.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    ap.add_argument("--noise", default="paper", choices=("none", "paper", "strong", "extreme"))
    ap.add_argument(
        "--every",
        type=int,
        default=None,
        help="steps between two drawn footprints (default: about 10 per episode, at least 4)",
    )
    ap.add_argument(
        "--gif-file",
        default=None,
        help="file whose episode becomes the GIF (default: A9 if chosen, else the tutorial, "
        "else the first file)",
    )
    ap.add_argument("--gif-every", type=int, default=3, help="steps between GIF frames (3)")
    args = ap.parse_args(argv)
    if args.max_steps is not None and args.max_steps < 1:
        ap.error("--max-steps must be >= 1")
    paths = [DATA / f for f in args.files]
    missing = [p.name for p in paths if not p.exists()]
    if missing:
        ap.error(f"no such file in {DATA}: {', '.join(missing)}")
    gif_file = args.gif_file or next((f for f in GIF_PREFERENCE if f in args.files), args.files[0])
    if gif_file not in args.files:
        ap.error(f"--gif-file {gif_file} is not among --files")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    for p in paths:
        tr, ep = trace_commonroad(p, seed=args.seed, noise=args.noise, max_steps=args.max_steps)
        bid = tr["benchmark_id"]
        (out / f"trace_{bid}.json").write_text(json.dumps(tr) + "\n")
        every = args.every or max(4, round(len(tr["t"]) / 10))
        fig_path = draw_figure(ep, tr, out / f"figure_{bid}.png", every)
        print(f"{p.name}: {outcome(tr)} -> {fig_path}", flush=True)
        if p.name == gif_file:
            gif = write_gif(ep, tr, out / f"episode_{bid}.gif", every=args.gif_every)
            print(f"  GIF -> {gif} ({gif.stat().st_size / 1e6:.2f} MB)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
