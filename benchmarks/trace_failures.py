"""Trace the collisions and off-road episodes of a nominal-vs-tube results folder.

Reads ``episodes.jsonl`` of a ``benchmarks/nominal_vs_tube.py`` run, replays every failed
episode of the chosen controllers with the per-step trace on (``run_episode`` with
``trajectory``), and writes ``traced.md`` next to the results: for each failure, what was hit
(the road's edge, a stopped or a moving car), the filter's status over the last 2 s before it,
the length of the run of ``infeasible`` steps that ended at it, the lateral perception error, the
steps whose residual fell outside the GP's ``W`` (robust controllers), and a cause read off
these, by the rules of :func:`cause`.

The replays run on the sources at hand; a failure that does not recur there is listed as such
(the record's sources are printed beside them).

Usage::

    python benchmarks/trace_failures.py benchmarks/results/layers
    python benchmarks/trace_failures.py benchmarks/results/layers --controllers paper-tube
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

from safe_tube_env.evaluation import code_fingerprint, provenance, run_episode

WINDOW_S = 2.0
"""Seconds before the failure that the trace summarizes."""


def _last_run(statuses: list[str], status: str) -> int:
    """Length of the run of ``status`` that ends at the last step."""
    n = 0
    for s in reversed(statuses):
        if s != status:
            break
        n += 1
    return n


def features(rec: dict[str, Any], dt: float = 0.05) -> dict[str, Any]:
    """What the trace of a failed episode ``rec`` (with ``trajectory``) says about its end.

    Returns a dict with ``kind`` (``"collision"``/``"off-road"``/``"none"``), ``time`` (s),
    ``hit`` (what was hit), ``window`` (status counts over the last :data:`WINDOW_S`),
    ``infeasible_run`` (steps), ``d_error`` (m, perceived minus true lateral offset at the
    end), ``w_outside`` (steps in the window with the residual outside ``W``), ``speed`` (m/s)
    and ``reasons`` (the distinct reasons in the window, most frequent first).
    """
    tr = rec["trajectory"]
    n = len(tr["t"])
    kind = "collision" if rec["collision"] else "off-road" if rec["offroad"] else "none"
    k0 = max(0, n - round(WINDOW_S / dt))
    window = tr["status"][k0:]
    counts = {s: window.count(s) for s in sorted(set(window))}
    reasons: dict[str, int] = {}
    for r in tr["reason"][k0:]:
        reasons[r] = reasons.get(r, 0) + 1
    hit = "-"
    if kind == "collision":
        near = tr["nearest_car"][-1]
        hit = "a stopped car" if near is not None and near[1] < 0.5 else "a moving car"
        if near is not None:
            hit += f" ({near[1]:.1f} m/s)"
    elif kind == "off-road":
        hit = "the left edge" if tr["d_true"][-1] > 0 else "the right edge"
    outside = sum(1 for c in tr["w_covered"][k0:] if c is False)
    # perception error beyond the sensor bound the shield assumed (per component)
    bound = tr.get("sensor_accuracy") or []
    errors = tr.get("ego_error", [])[k0:]
    beyond = 0
    worst = [0.0, 0.0, 0.0, 0.0]
    for e in errors:
        worst = [max(w, abs(x)) for w, x in zip(worst, e, strict=True)]
        if bound and any(abs(x) > b + 1e-12 for x, b in zip(e, bound, strict=True)):
            beyond += 1
    return {
        "kind": kind,
        "time": float(tr["t"][-1]) if n else 0.0,
        "hit": hit,
        "window": counts,
        "infeasible_run": _last_run(tr["status"], "infeasible"),
        "d_error": float(tr["d_perceived"][-1] - tr["d_true"][-1]) if n else 0.0,
        "w_outside": outside,
        "beyond_sensor": beyond,
        "window_steps": len(errors),
        "worst_error": worst,
        "sensor_bound": list(bound),
        "speed": float(tr["v"][-1]) if n else 0.0,
        "reasons": sorted(reasons, key=lambda r: -reasons[r])[:3],
    }


def cause(controller: str, f: dict[str, Any]) -> str:
    """The cause read off the features ``f`` of a failure of ``controller``.

    * the ego's perception error beyond the sensor bound the shield assumed
      (``ShieldConfig.sensor_accuracy``) on a step of the window: the premise of every
      certificate (the perceived state within that bound of the truth) failed;
    * a run of at least 5 ``infeasible`` steps into the failure: the QP lost feasibility and
      the fallback input (the shifted previous nominal input plus ``K(x - xbar)``) does not
      keep the car in the set;
    * else, a nominal controller (``nominal``, ``paper-nominal``): its constraints hold for the
      nominal state only, so the noise takes the true state across a bound the plan touched
      (no tube margin; the failure the tube MPC is built to remove);
    * else, a robust controller with residuals outside ``W`` in the window: the tube's premise
      (every residual inside ``W``) failed before the failure;
    * else: not explained by these features (traced by hand in the docs).
    """
    if f["kind"] == "none":
        return "did not recur on these sources"
    if f.get("beyond_sensor", 0) > 0:
        names = ("x", "y", "speed", "heading")
        over = [
            f"{n} {w:.2f} > {b:g}"
            for n, w, b in zip(names, f["worst_error"], f["sensor_bound"], strict=True)
            if w > b
        ]
        return (
            f"perception error beyond the shield's sensor bound on {f['beyond_sensor']} of the "
            f"{f['window_steps']} steps of the last {WINDOW_S:g} s ({', '.join(over)})"
        )
    if f["infeasible_run"] >= 5:
        run = f["infeasible_run"]
        return f"QP infeasible for the last {run} steps; the fallback input left the set"
    if controller in ("nominal", "paper-nominal"):
        return "no tube margin: the nominal plan's bound is crossed by the noise"
    if f["w_outside"] > 0:
        return (
            f"tube premise broken: {f['w_outside']} residuals outside W in the last {WINDOW_S:g} s"
        )
    return "not explained by the trace features"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a nominal_vs_tube.py output folder")
    ap.add_argument(
        "--controllers",
        nargs="+",
        default=["paper-nominal", "paper-tube"],
        help="the controllers whose failures are traced (default: the paper rows)",
    )
    args = ap.parse_args(argv)
    path = args.folder / "episodes.jsonl"
    if not path.is_file():
        ap.error(f"{path} does not exist: give a folder written by benchmarks/nominal_vs_tube.py")
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    failed = [
        r
        for r in records
        if r["controller"] in args.controllers and (r["collision"] or r["offroad"])
    ]
    failed.sort(key=lambda r: (r["controller"], r["scenario"], r["seed"]))
    rows = []
    try:
        from tqdm import tqdm

        it: Any = tqdm(failed, desc="replaying failures", unit="ep")
    except ImportError:  # pragma: no cover - tqdm is a dependency
        it = failed
    for r in it:
        job = {k: r[k] for k in ("scenario", "noise", "controller", "seed", "max_steps")}
        rec = run_episode({**job, "trajectory": True})
        f = features(rec)
        rows.append((r, f, cause(r["controller"], f)))
    lines = [
        "# Traced failures",
        "",
        f"{len(failed)} failed episodes of {', '.join(args.controllers)} in "
        f"`{path.name}` (records on sources "
        f"{', '.join(sorted({'`' + str(r.get('code')) + '`' for r in failed})) or '-'}), "
        f"replayed on sources `{code_fingerprint()}`; {provenance()}.",
        "",
        "| controller | scenario | seed | failure | at s | hit | speed m/s | statuses, last 2 s "
        "| infeasible run | lateral perception error m | residuals outside W | cause | reasons |",
        "|---|---|---:|---|---:|---|---:|---|---:|---:|---:|---|---|",
    ]
    for r, f, c in rows:
        win = ", ".join(f"{k} {v}" for k, v in f["window"].items())
        lines.append(
            f"| {r['controller']} | {r['scenario']} | {r['seed']} | {f['kind']} | "
            f"{f['time']:.2f} | {f['hit']} | {f['speed']:.1f} | {win} | {f['infeasible_run']} | "
            f"{f['d_error']:+.2f} | {f['w_outside']} | {c} | {'; '.join(f['reasons'])} |"
        )
    summary: dict[tuple[str, str], int] = {}
    for r, _, c in rows:
        key = (r["controller"], re.split(r":| for | on the | on \d", c)[0])
        summary[key] = summary.get(key, 0) + 1
    lines += ["", "| controller | cause | episodes |", "|---|---|---:|"]
    lines += [f"| {k[0]} | {k[1]} | {v} |" for k, v in sorted(summary.items())]
    text = "\n".join(lines) + "\n"
    notes = args.folder / "traced_notes.md"
    if notes.is_file():  # the causes traced by hand, kept beside the replayed features
        text += "\n" + notes.read_text()
    (args.folder / "traced.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
