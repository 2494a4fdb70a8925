"""Recursive feasibility of the tube MPC's continuation (``docs/tube_mpc.md``).

From recorded shield steps of real closed-loop episodes (``SafeTube-v0``, paper noise, the
paper's pipeline without the backup layer), each accepted plan-tracking solve is followed by
sampled admissible next states, and the continuation QP the filter would solve at the next step
is built with the filter's own code:

* the explicit candidate of the argument (the previous solution shifted by one step, the last
  input ``u_e``, the ``xi`` that represents the new state in the tube) is checked row by row
  against that QP's constraints, with no solver: this is the independent truth;
* the QP solver must then report the QP feasible.

A next state is admissible when it lies in the tube around the nominal next state,
``x+ in xbar_1 ⊕ Z`` (the premise of the tube, which a disturbance in ``W`` gives); it is drawn
at vertices and uniformly in the tube's zonotope. The new last step must also be admissible
(the extended reference end inside the region with its margins); the test counts how often it
was, and asserts the implication for every case.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import TubeMPCAgent
from safe_tube_env.control.lqr import heading_frame
from safe_tube_env.control.mpc import NominalMPC, TubeMPC, TubeSet
from safe_tube_env.shield import PAPER_PIPELINE
from safe_tube_env.shield.candidate import StepSolver, continuation_reference
from safe_tube_env.shield.region import continuation_region, tube_corners
from safe_tube_env.shield.types import Continuation, FreeRegion
from safe_tube_env.wrappers import ShieldConfig

N_SAMPLES = 4  # next states per recorded step


def _row_violation(
    mpc: TubeMPC | NominalMPC,
    x_next: np.ndarray,
    cont: Continuation,
    region: FreeRegion,
    r_ref: np.ndarray,
    u_ref: np.ndarray,
    rng_xi: Any,
) -> float:
    """Max violation of the continuation QP's rows by the argument's explicit candidate.

    The rows are those of the problem (footprint in the region, speed, heading, inputs, and
    the terminal equality, held as equality rows); the drift look-ahead rows that follow them
    are a viability margin that the MPC drops when they make the QP infeasible, and are not
    checked.
    """
    ws = mpc._ws
    N = mpc.config.horizon
    n_c = int(region.face_steps.any(axis=0).sum())
    n_rows = (N + 1) * (n_c + 4)
    ts = cont.solution.tube
    assert ts is not None
    m = ts.G_init.shape[1]
    # xi of the new state in the held tube (frame of the continuation's reference start)
    T0 = heading_frame(float(r_ref[0, 3]))
    e = T0 @ (x_next - cont.solution.xbar[1]) - ts.Z_local.center
    if m:
        xi = rng_xi
    else:
        xi = np.zeros(0)
    assert np.allclose(ts.G_init @ xi, e, atol=1e-9)
    u_cand = np.vstack((cont.solution.ubar[1:], u_ref[-1:]))
    z = np.concatenate(((u_cand - u_ref).reshape(-1), xi))
    g = ws.G[:n_rows] @ z - ws.h[:n_rows]
    bounds = np.maximum(ws.lb - z, z - ws.ub)
    terminal = np.abs(ws.A @ z - ws.b)  # the terminal equality xbar_N = x_ref_N
    assert ws.A.shape[0] == 4
    return max(
        float(g.max(initial=-np.inf)),
        float(bounds.max(initial=-np.inf)),
        float(terminal.max(initial=-np.inf)),
    )


def _end_admissible(
    mpc: TubeMPC | NominalMPC, cont_region: FreeRegion, r_end: np.ndarray, ts: TubeSet
) -> bool:
    """Whether the extended reference end meets the last step's rows (tightened), exactly."""
    from safe_tube_env.control.mpc import tighten_constraints

    N = mpc.config.horizon
    poly = cont_region.polytope
    active = cont_region.face_steps[N]
    thetas = np.full(N + 1, float(r_end[3]))
    tc = tighten_constraints(
        poly.A, poly.b, ts.Z_local, thetas, mpc.config, ts.KZ_lo, ts.KZ_hi, np.arange(N + 1)
    )
    lhs = poly.A[active] @ r_end[:2]
    return bool(np.all(lhs <= tc.b_tight[N, active] + 1e-9))


@pytest.mark.parametrize(("scenario", "seed"), [("curve", 3), ("overtake", 5), ("intersection", 4)])
def test_continuation_is_feasible_after_any_admissible_next_state(scenario: str, seed: int) -> None:
    env = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
    obs, info = env.reset(seed=seed)
    agent = TubeMPCAgent(env, ShieldConfig(backup_check=False))
    filt = agent.filter
    rng = np.random.default_rng(seed)
    cases = admissible = checked_steps = 0
    for _ in range(200):
        action, _ = agent.predict(obs)
        cont = filt.state.continuation
        if cont is not None:
            checked_steps += 1
            mpc = filt.solvers()[0]
            saved_plan = copy.deepcopy(mpc._plan)
            continued = continuation_reference(
                filt.setup, info["perception"], cont, filt.state.plan, cont.time + filt.dt
            )
            assert continued is not None
            r_ref, u_ref = continued
            region = continuation_region(cont.region, cont.region, mpc.config.horizon)
            ts = cont.solution.tube
            assert ts is not None
            T0 = heading_frame(float(r_ref[0, 3]))
            m = ts.G_init.shape[1]
            end_ok = _end_admissible(mpc, region, r_ref[-1], ts)
            for j in range(N_SAMPLES):
                xi = rng.choice([-1.0, 1.0], size=m) if j % 2 == 0 else rng.uniform(-1, 1, m)
                x_next = cont.solution.xbar[1] + T0.T @ (ts.Z_local.center + ts.G_init @ xi)
                solver = StepSolver(filt.setup, mpc, x_next, None, region, cont.time + filt.dt, {})
                sol, _ = solver.solve_in(r_ref, u_ref, region, None, None, ts, shift=False)
                viol = _row_violation(mpc, x_next, cont, region, r_ref, u_ref, xi)
                cases += 1
                if end_ok:
                    admissible += 1
                    # to the tolerance the solver's previous answer was accepted with
                    assert viol <= 1e-6, f"candidate violates a row by {viol:.2e}"
                    assert sol.status == "ok", "continuation QP infeasible after a feasible step"
            mpc._plan = saved_plan
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    # at least 350 cases per scenario, over 10^3 in the three
    assert cases >= 350, f"only {cases} cases recorded"
    # the extended end is inside the region's margins on most steps (the assumption of the
    # argument; where it fails the filter falls back and reports it)
    assert admissible >= 0.9 * cases, f"end admissible in {admissible} of {cases} cases"


def test_region_holds_the_continuations_end_pose() -> None:
    """The step's IRIS region holds the tube corners of the continuation's new last pose.

    They are required points of the region (``docs/tube_mpc.md``, step 3): the continuation's
    terminal constraint puts its nominal there, so a region without them can make the
    continuation infeasible. Checked on the paper's pipeline (tube MPC, no backup layer) on a
    curve seed whose continuation steps start at step 100 (a refactor once took the corners at
    the step's own reference instead, and the episode then went another way).
    """
    env = gym.make("SafeTube-v0", scenario="curve", noise="paper")
    obs, info = env.reset(seed=883037)
    agent = TubeMPCAgent(env, PAPER_PIPELINE)
    filt = agent.filter
    checked = 0
    for _ in range(140):
        cont = filt.state.continuation
        plan = filt.state.plan
        perception = info["perception"]
        action, _ = agent.predict(obs)
        res = agent.last_result
        assert res is not None
        # IRIS holds its required points unless it reports a conflict (a point in an
        # obstacle); a continued step reports the continuation's region, not the step's
        fresh = "iris: conflict" not in res.reason and "continuation" not in res.reason
        if cont is not None and res.iris_A.size and fresh:
            ref = continuation_reference(filt.setup, perception, cont, plan, perception.time)
            assert ref is not None and cont.solution.tube is not None
            end = ref[0][filt.setup.mpc.horizon]
            corners = tube_corners(
                filt.setup, perception, cont.solution.tube, end[:2], float(end[3])
            ).reshape(-1, 2)
            slack = corners @ res.iris_A.T - res.iris_b
            assert np.all(slack <= 1e-6), f"corner outside the region by {slack.max():.3e} m"
            checked += 1
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    assert checked >= 20, f"only {checked} steps with a continuation"
