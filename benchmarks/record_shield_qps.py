"""Record the QPs the tube shield solves, with the map from a QP solution to the applied input.

Runs ``TubeMPCShield`` (tube, GP-learned W, DAQP) around the scripted policy of
``benchmarks/shield_timing.py`` (full throttle, slow steering sine) on the three paper scenarios
and keeps every QP that DAQP solved: ``P, q, G, h, lb, ub`` (the ``qpsolvers`` form) and the
affine map ``u_raw = c + M z`` from a solution ``z`` to the input the MPC applies before clipping
(``u = ubar_0 + K (x_0 - xbar_0)``, both affine in ``z``), checked against the MPC's own ``u``
when recorded. ``tests/test_qp_proxsuite.py`` re-solves them with every backend.

Usage::

    python benchmarks/record_shield_qps.py --steps 150 --seeds 2 --keep 20 \
        --out tests/data/shield_qps.npz
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import qpsolvers

import safe_tube_env  # noqa: F401
from safe_tube_env.control.lqr import heading_frame
from safe_tube_env.control.mpc import NominalMPC, TubeMPC
from safe_tube_env.control.qp import QPWorkspace, solve_qp
from safe_tube_env.evaluation import code_fingerprint, provenance
from safe_tube_env.wrappers import TubeMPCShield

FIELDS = ("P", "q", "G", "h", "lb", "ub", "M", "c")


def record(steps: int, seeds: int) -> list[dict[str, np.ndarray]]:
    """Every DAQP-solved shield QP of the scripted run, with its input map."""
    out: list[dict[str, np.ndarray]] = []
    orig = TubeMPC._extract

    def extract(self: Any, z: Any, x0: Any, xr: Any, ur: Any, ts: Any, *rest: Any) -> Any:
        sol = orig(self, z, x0, xr, ur, ts, *rest)
        ws = self._ws
        T0 = heading_frame(xr[0, 3])
        K = ts.lqr.K_loc @ T0
        E0 = np.zeros((2, ws.n_var))
        E0[:, :2] = np.eye(2)
        M = E0 - K @ self._S_view[0]
        c = ur[0] + K @ (x0 - xr[0] - self._s_view[0])
        u_raw = c + M @ z
        if not np.allclose(self._clip_input(u_raw)[0], sol.u, atol=1e-9):
            raise RuntimeError("the recorded input map does not reproduce the MPC's input")
        out.append(
            {
                "P": ws.P.copy(),
                "q": ws.q.copy(),
                "G": ws.G.copy(),
                "h": ws.h.copy(),
                "lb": ws.lb.copy(),
                "ub": ws.ub.copy(),
                "M": M,
                "c": c,
            }
        )
        return sol

    for cls in (NominalMPC, TubeMPC):
        cls._extract = extract  # type: ignore[method-assign,assignment]
    try:
        for scen in ("overtake", "intersection", "curve"):
            for seed in range(seeds):
                env = TubeMPCShield(gym.make("SafeTube-v0", scenario=scen, noise="paper"))
                env.reset(seed=seed)
                for k in range(steps):
                    a = np.array([1.0, 0.3 * np.sin(0.05 * k)], dtype=np.float32)
                    _, _, term, trunc, _ = env.step(a)
                    if term or trunc:
                        break
                env.close()
    finally:
        for cls in (NominalMPC, TubeMPC):
            del cls._extract  # the inherited method again
    return out


def workspace(qp: dict[str, np.ndarray]) -> QPWorkspace:
    """A :class:`QPWorkspace` holding a recorded QP."""
    ws = QPWorkspace()
    ws.ensure(qp["P"].shape[0], qp["G"].shape[0])
    for f in ("P", "q", "G", "h", "lb", "ub"):
        getattr(ws, f)[...] = qp[f]
    return ws


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--keep", type=int, default=20, help="QPs written (hardest first)")
    ap.add_argument("--out", type=Path, default=Path("tests/data/shield_qps.npz"))
    args = ap.parse_args()
    qps = record(args.steps, args.seeds)
    # rank by how far proxsuite with the former settings (through qpsolvers, box rows stacked
    # into C, eps_abs 1e-9, eps_rel 0, max_iter 1000) lands from DAQP (inf: not solved)
    score = []
    for qp in qps:
        ref = solve_qp(workspace(qp), "daqp")
        assert ref.x is not None
        u_ref = qp["c"] + qp["M"] @ ref.x
        try:
            x = qpsolvers.solve_qp(
                qp["P"],
                qp["q"],
                qp["G"],
                qp["h"],
                lb=qp["lb"],
                ub=qp["ub"],
                solver="proxqp",
                backend="dense",
                eps_abs=1e-9,
                eps_rel=0.0,
                max_iter=1000,
            )
        except Exception:
            x = None
        d = np.inf if x is None else float(np.abs(qp["c"] + qp["M"] @ x - u_ref).max())
        score.append(d)
    order = np.argsort(score)[::-1]
    rng = np.random.default_rng(0)
    n_hard = min(args.keep * 3 // 5, int(np.sum(np.asarray(score) > 1e-4)))
    rest = rng.choice(
        order[n_hard:], size=min(args.keep - n_hard, len(order) - n_hard), replace=False
    )
    keep = sorted([*order[:n_hard].tolist(), *rest.tolist()])
    arrays: dict[str, Any] = {}
    for i, j in enumerate(keep):
        for f in FIELDS:
            arrays[f"{i}_{f}"] = qps[j][f]
    arrays["meta"] = np.array(
        f"{len(keep)} of {len(qps)} DAQP-solved shield QPs ({n_hard} where proxsuite "
        f"with the former settings failed or differed by > 1e-4); {provenance()}; "
        f"steps {args.steps}, seeds {args.seeds}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    bad = np.asarray(score)
    n_off = int(np.sum(np.isfinite(bad) & (bad > 1e-4)))
    print(
        f"recorded {len(qps)} QPs (code {code_fingerprint()}); old proxsuite settings: "
        f"{int(np.sum(~np.isfinite(bad)))} not solved, {n_off} "
        f"off by > 1e-4; kept {len(keep)} -> {args.out} ({args.out.stat().st_size / 1e3:.0f} kB)"
    )


if __name__ == "__main__":
    main()
