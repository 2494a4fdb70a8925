"""The controllers :class:`NominalMPC` and :class:`TubeMPC`: gains and tube cache, the QP
assembly over the compiled kernels, ``solve`` and the fallback (shifted plan, else braking);
:func:`inputs_from_states` for reference inputs.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.control.invariant import mrpi_zonotope
from safe_tube_env.control.lqr import HeadingFrameLQR, heading_frame, heading_frame_lqr
from safe_tube_env.control.mpc.config import (
    N_U,
    N_X,
    DisturbanceLike,
    MPCConfig,
    MPCSolution,
    TightenedConstraints,
    TubeSet,
)
from safe_tube_env.control.mpc.kernels import (
    N_PRM,
    P_DT,
    P_DTH_HI,
    P_DTH_LO,
    P_L,
    P_LEN,
    P_PE,
    P_Q,
    P_R,
    P_SPREAD_HI,
    P_SPREAD_LO,
    P_TTS,
    P_U_HI,
    P_U_LO,
    P_V_HI,
    P_V_LO,
    P_WID,
    P_WT,
    P_XI,
    assemble_kernel,
    lookahead_kernel,
)
from safe_tube_env.control.mpc.tightening import tighten_constraints, tube_bounds
from safe_tube_env.control.mpc.tube import box_of, inner_zonotope, round_kernel, wrap_angle
from safe_tube_env.control.qp import QPWorkspace, solve_qp
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.geometry import HPolytope, Zonotope

FloatArray = NDArray[np.float64]
Status = Literal["ok", "fallback", "infeasible"]

__all__ = ["NominalMPC", "TubeMPC", "inputs_from_states"]


def inputs_from_states(x_ref: ArrayLike, dt: float, wheelbase: float) -> FloatArray:
    """Reference inputs that reproduce a state trajectory's speed and heading changes.

    ``a_k = (v_{k+1} - v_k) / dt``; ``delta_k = atan(L kappa_k)`` with
    ``kappa_k = wrap(theta_{k+1} - theta_k) / l_k`` and ``l_k = v_k dt + a_k dt² / 2`` (0 where
    the car barely moves, ``l_k < 1e-6`` m).

    Parameters
    ----------
    x_ref : array_like, shape (N + 1, 4)
        Reference states.
    dt : float
        Step, s.
    wheelbase : float
        Wheelbase ``L``, m.

    Returns
    -------
    ndarray, shape (N, 2)
    """
    xr = np.asarray(x_ref, dtype=float)
    a = np.diff(xr[:, 2]) / dt
    dth = np.angle(np.exp(1j * np.diff(xr[:, 3])))
    ell = xr[:-1, 2] * dt + 0.5 * a * dt * dt
    moving = ell > 1e-6
    kappa = np.where(moving, dth / np.where(moving, ell, 1.0), 0.0)
    return np.column_stack([a, np.arctan(wheelbase * kappa)])


# --------------------------------------------------------------------------------- the MPC
@dataclass
class _Plan:
    ubar: FloatArray
    xbar: FloatArray
    used: int = 0


@dataclass
class _Buffers:
    pred: FloatArray = field(default_factory=lambda: np.zeros(0))
    S: FloatArray = field(default_factory=lambda: np.zeros(0))
    QS: FloatArray = field(default_factory=lambda: np.zeros(0))
    s: FloatArray = field(default_factory=lambda: np.zeros(0))
    lin: FloatArray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class _KernelData:
    """Per-tube constants of the compiled assembly (derived once from a cached :class:`TubeSet`).

    ``prm`` packs the scalars at the ``_P_*`` offsets; the bounds are those of
    :func:`tighten_constraints` for this tube (copied into each solve's result).
    """

    config: MPCConfig
    tube: TubeSet
    Zc: FloatArray
    Zg: FloatArray
    Gi: FloatArray
    P_loc: FloatArray
    K_loc: FloatArray
    prm: FloatArray
    v_bounds: FloatArray
    dtheta_bounds: FloatArray
    u_lo: FloatArray
    u_hi: FloatArray


@dataclass(frozen=True)
class _TubeMemo:
    """The last robust query of :meth:`_LTVMPC.tube` and its answer.

    ``W`` with its read-only ``lo``, ``hi`` arrays (recognized by identity), the LQR and tube
    cache keys the query mapped to, and the cached tube.
    """

    v_ref: float
    theta_ref: float
    W: Any
    lo: FloatArray
    hi: FloatArray
    lqr_key: int
    key: tuple[Any, ...]
    tube: TubeSet


class _LTVMPC:
    """Shared machinery of :class:`NominalMPC` and :class:`TubeMPC` (``robust`` switches)."""

    robust: bool = False

    def __init__(self, config: MPCConfig | None = None) -> None:
        self.config = config if config is not None else MPCConfig()
        self.model = KinematicBicycle(self.config.wheelbase)
        self._lqr_cache: OrderedDict[int, HeadingFrameLQR] = OrderedDict()
        self._tube_cache: OrderedDict[tuple[Any, ...], TubeSet] = OrderedDict()
        self._tube_memo: _TubeMemo | None = None  # the last robust query (_remember_tube)
        self._ws = QPWorkspace()
        self._buf = _Buffers()
        self._plan: _Plan | None = None
        self._Qloc = np.diag(np.asarray(self.config.Q, dtype=float))
        self._Rloc = np.diag(np.asarray(self.config.R, dtype=float))
        half = 0.5 * (self.config.u_hi - self.config.u_lo)
        self._Wt = self.config.target_weight * np.diag(1.0 / half**2)
        self._zero_Z = Zonotope(np.zeros(N_X), np.zeros((N_X, 0)))
        self._S_view = np.zeros((0, N_X, 0))
        self._s_view = np.zeros((0, N_X))
        self._zero_tubes: dict[int, TubeSet] = {}
        self._kernel_data: dict[int, _KernelData] = {}
        self._no_target = np.zeros(N_U)
        self._wq = np.asarray(self.config.w_quantum, dtype=np.float64)
        self._u_lo, self._u_hi = self.config.u_lo, self.config.u_hi
        self._u_bounds = (self._u_lo.tolist(), self._u_hi.tolist())

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the previous plan (warm/fallback state); caches of gains and tubes are kept."""
        self._plan = None

    # ------------------------------------------------------------------ gains and tubes
    def lqr(self, v_ref: float) -> HeadingFrameLQR:
        """Heading-frame LQR at the quantized design speed ``max(v_ref, v_floor)`` (cached)."""
        cfg = self.config
        key = round(max(float(v_ref), cfg.v_floor) / cfg.speed_quantum)
        hit = self._lqr_cache.get(key)
        if hit is not None:
            return hit
        speed = max(key * cfg.speed_quantum, cfg.v_floor)
        lqr = heading_frame_lqr(self.model, speed, cfg.dt, self._Qloc, self._Rloc, cfg.v_floor)
        self._lqr_cache[key] = lqr
        if len(self._lqr_cache) > 4 * cfg.cache_size:
            self._lqr_cache.popitem(last=False)
        return lqr

    def tube(self, v_ref: float, theta_ref: float, W: DisturbanceLike | None) -> TubeSet:
        """Gain and RPI tube for a reference speed/heading and a global-frame disturbance box.

        See the module docstring ("Caching of Z") for the conservative quantization.
        """
        cfg = self.config
        memo = self._tube_memo
        if (
            memo is not None
            and memo.W is W
            and memo.lo is getattr(W, "lo", None)
            and memo.hi is getattr(W, "hi", None)
            and memo.v_ref == float(v_ref)
            and memo.theta_ref == float(theta_ref)
            and self._lqr_cache.get(memo.lqr_key) is memo.tube.lqr
            and self._tube_cache.get(memo.key) is memo.tube
        ):
            # the last query again (a step asks for the tube at one reference start several
            # times): the same LQR and cache key, so the same cached tube, moved to the end
            self._tube_cache.move_to_end(memo.key)
            return memo.tube
        lqr = self.lqr(v_ref)
        if W is None or not self.robust:
            zt = self._zero_tubes.get(id(lqr))
            if zt is None or zt.lqr is not lqr:
                zero = np.zeros(2)
                zt = TubeSet(lqr, self._zero_Z, self._zero_Z, np.zeros((N_X, 0)), True, zero, zero)
                if len(self._zero_tubes) > 4 * cfg.cache_size:
                    self._zero_tubes.clear()
                self._zero_tubes[id(lqr)] = zt
            return zt
        lo, hi = box_of(W)
        wq = self._wq
        ratio = 0.0 if cfg.w_quantum_ratio is None else float(cfg.w_quantum_ratio)
        # uniform grid (ratio 0): floor/ceil to w_quantum; else the geometric grid
        ilo, ihi = np.empty(N_X, dtype=np.int64), np.empty(N_X, dtype=np.int64)
        lo_q, hi_q = np.empty(N_X), np.empty(N_X)
        round_kernel(np.ascontiguousarray(lo), wq, ratio, False, ilo, lo_q)
        round_kernel(np.ascontiguousarray(hi), wq, ratio, True, ihi, hi_q)
        ith = round(float(theta_ref) / cfg.heading_quantum) if cfg.W_frame == "global" else 0
        key = (round(lqr.speed / cfg.speed_quantum), ith, tuple(ilo.tolist()), tuple(ihi.tolist()))
        hit = self._tube_cache.get(key)
        if hit is not None:
            self._tube_cache.move_to_end(key)
            self._remember_tube(v_ref, theta_ref, W, key, hit)
            return hit
        th_q = ith * cfg.heading_quantum
        T = heading_frame(th_q) if cfg.W_frame == "global" else np.eye(N_X)
        center = T @ (0.5 * (lo_q + hi_q))
        Gw = T @ np.diag(0.5 * (hi_q - lo_q))
        Gw = Gw[:, np.abs(Gw).sum(axis=0) > 0.0]
        rho = float(np.hypot(*np.maximum(np.abs(lo_q[:2]), np.abs(hi_q[:2]))))
        infl = 2.0 * np.sin(0.25 * cfg.heading_quantum) * rho if cfg.W_frame == "global" else 0.0
        if infl > 0.0:
            Gw = np.hstack([Gw, infl * np.eye(N_X)[:, :2]])
        W_loc = Zonotope(center, Gw)
        Z = mrpi_zonotope(lqr.A_K, W_loc, eps=cfg.mrpi_eps, max_order=cfg.mrpi_max_order)
        block = Gw.shape[1]
        if Z.n_generators % max(block, 1) != 0:
            block += N_X  # mrpi inflates rank-deficient W by the identity (4 extra columns)
        G_init, exact = inner_zonotope(Z, cfg.init_generators, block)
        KZ = Z.linear_map(lqr.K_loc)
        eye = np.eye(N_U)
        ts = TubeSet(
            lqr=lqr,
            Z_local=Z,
            W_local=W_loc,
            G_init=G_init,
            init_exact=exact,
            KZ_lo=-KZ.support(-eye),
            KZ_hi=KZ.support(eye),
        )
        self._tube_cache[key] = ts
        if len(self._tube_cache) > cfg.cache_size:
            self._tube_cache.popitem(last=False)
        self._remember_tube(v_ref, theta_ref, W, key, ts)
        return ts

    def _remember_tube(
        self, v_ref: float, theta_ref: float, W: DisturbanceLike, key: tuple[Any, ...], ts: TubeSet
    ) -> None:
        """Keep the last robust query of :meth:`tube`, for a box ``W`` with read-only arrays.

        Such a ``W`` (e.g. ``learning.DisturbanceBound``, frozen with read-only ``lo``, ``hi``)
        is recognized again by the identity of the object and of its two arrays.
        """
        lo, hi = getattr(W, "lo", None), getattr(W, "hi", None)
        if (
            isinstance(lo, np.ndarray)
            and isinstance(hi, np.ndarray)
            and not lo.flags.writeable
            and not hi.flags.writeable
        ):
            cfg = self.config
            lqr_key = round(max(float(v_ref), cfg.v_floor) / cfg.speed_quantum)
            self._tube_memo = _TubeMemo(float(v_ref), float(theta_ref), W, lo, hi, lqr_key, key, ts)
        else:
            self._tube_memo = None

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        x: ArrayLike,
        x_ref: ArrayLike,
        u_ref: ArrayLike,
        X_c: HPolytope,
        W: DisturbanceLike | None = None,
        u_target: ArrayLike | None = None,
        terminal_set: HPolytope | None = None,
        state_sets: Mapping[int, HPolytope] | None = None,
        face_steps: NDArray[np.bool_] | None = None,
        tube: TubeSet | None = None,
        shift_on_failure: bool = True,
        terminal_equality: bool = False,
    ) -> MPCSolution:
        """Solve the MPC for the current (perceived) state; never raises on infeasibility.

        Parameters
        ----------
        x : array_like, shape (4,)
            Current state ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
        x_ref : array_like, shape (N + 1, 4)
            Reference states at ``t + k dt`` (headings unwrapped along the horizon).
        u_ref : array_like, shape (N, 2)
            Reference inputs (see :func:`inputs_from_states`).
        X_c : HPolytope
            Convex free region on ``(p_x, p_y)`` (IRIS); the car's footprint must stay inside.
        W : DisturbanceBound, (lo, hi) tuple or Zonotope, optional
            One-step disturbance set, in the frame set by ``config.W_frame`` (required by
            :class:`TubeMPC`, ignored by
            :class:`NominalMPC`); a Zonotope is replaced by its bounding box.
        u_target : array_like, shape (2,), optional
            Policy-target mode: minimize ``target_weight ||u - u_target||²`` (normalized inputs)
            of the *applied* input plus ``target_tracking_scale`` times the tracking cost.
        terminal_set : HPolytope, optional
            Extra constraint ``xbar_N in terminal_set`` (4-D, e.g. the backup's tube).
        state_sets : mapping of int to HPolytope, optional
            Extra constraints ``xbar_k in state_sets[k]`` (4-D), ``k in 0..N``.
        face_steps : ndarray of bool, shape (N + 1, n_c), optional
            A time-varying free region: face ``j`` of ``X_c`` constrains step ``k`` only where
            ``face_steps[k, j]``, so step ``k``'s region is ``X_c^k = {p : H_j p <= b_j for the
            active j}`` (the faces that separate obstacles whose time window does not meet
            step ``k``'s are left out there; see
            :func:`safe_tube_env.shield.region.iris_region`). The inactive
            entries of the returned ``constraints.b_tight`` are ``+inf``. Default: every face
            at every step. Rows active at no step are dropped (``constraints`` then lists the
            others only).
        tube : TubeSet, optional
            Use this tube (gain ``K``, ``Z`` and its initial-constraint generators) instead of
            the one :meth:`tube` gives for ``x_ref[0]`` and ``W`` (``W`` is then not used). A
            previous solve's ``MPCSolution.tube`` keeps that solve's tightening exactly, which
            the recursive-feasibility argument of the shifted solution needs
            (``docs/tube_mpc.md``).
        terminal_equality : bool, default False
            End the nominal on the reference, ``xbar_N = x_ref_N``, as equality rows of the
            QP (solved exactly by the active-set backends; a pair of opposite inequalities
            would hold only to the solver's primal tolerance). The terminal set of the
            recursive-feasibility argument (``docs/tube_mpc.md``).
        shift_on_failure : bool, default True
            On an infeasible QP, fall back to the shifted previous plan (status
            ``"fallback"``, advancing it) or to braking (``"infeasible"``). ``False`` reports
            ``"infeasible"`` and leaves the previous plan untouched, for a caller that has
            another QP to try before falling back.

        Returns
        -------
        MPCSolution
        """
        cfg = self.config
        N = cfg.horizon
        t0 = time.perf_counter()
        x0 = np.array(x, dtype=float).reshape(-1)
        xr = np.array(x_ref, dtype=float)
        ur = np.array(u_ref, dtype=float)
        if x0.shape != (N_X,) or xr.shape != (N + 1, N_X) or ur.shape != (N, N_U):
            raise ValueError(
                f"need x (4,), x_ref ({N + 1}, 4), u_ref ({N}, 2); got {x0.shape}, {xr.shape}, "
                f"{ur.shape}"
            )
        if X_c.dim != 2:
            raise ValueError(f"X_c must be a 2-D HPolytope, got dimension {X_c.dim}")
        if self.robust and W is None and tube is None:
            raise ValueError("TubeMPC.solve needs a disturbance set W (or a tube)")
        if face_steps is not None:
            face_steps = np.asarray(face_steps)
            if face_steps.dtype != np.bool_ or face_steps.shape != (N + 1, X_c.n_constraints):
                raise ValueError(
                    f"face_steps must be a bool array of shape ({N + 1}, {X_c.n_constraints}) "
                    f"(steps 0..N x faces of X_c), got {face_steps.dtype} {face_steps.shape}"
                )
            keep = face_steps.any(axis=0)
            if not keep.all():  # rows that constrain no step
                X_c = HPolytope(X_c.A[keep], X_c.b[keep])
                face_steps = face_steps[:, keep]
            if face_steps.all():
                face_steps = None
        th_ref0 = float(xr[0, 3])
        x0[3] = th_ref0 + ((float(x0[3]) - th_ref0 + math.pi) % (2.0 * math.pi) - math.pi)
        try:
            ts = tube if tube is not None else self.tube(xr[0, 2], xr[0, 3], W)
        except ValueError:
            ts = self.tube(xr[0, 2], xr[0, 3], None)
            return self._fallback(x0, xr, ts, {"z_s": time.perf_counter() - t0}, None)
        if float(x0[2]) < cfg.recovery_speed:
            X_c = self._recovery_region(x0, xr, X_c, ts, face_steps)
        t1 = time.perf_counter()
        timings = {"z_s": t1 - t0}
        lookahead = cfg.lookahead_time > 0.0
        args = (x0, xr, ur, X_c, ts, u_target, terminal_set, state_sets)
        cons = self._assemble(*args, lookahead, face_steps)
        if terminal_equality:
            self._ws.set_equalities(self._S_view[N], -self._s_view[N])
        t2 = time.perf_counter()
        timings["assembly_s"] = t2 - t1
        opts = dict(cfg.solver_options)
        res = solve_qp(self._ws, cfg.solver, opts)
        timings["solve_s"] = res.solve_s
        if lookahead and (not res.found or res.x is None):
            # the drift look-ahead is a viability margin, not a constraint of the problem
            cons = self._assemble(*args, False, face_steps)
            if terminal_equality:
                self._ws.set_equalities(self._S_view[N], -self._s_view[N])
            res = solve_qp(self._ws, cfg.solver, opts)
            timings["solve_s"] += res.solve_s
        if not res.found or res.x is None:
            return self._fallback(x0, xr, ts, timings, cons, shift_on_failure)
        return self._extract(res.x, x0, xr, ur, ts, timings, cons)

    # ------------------------------------------------------------------ internals
    def _recovery_region(
        self,
        x0: FloatArray,
        xr: FloatArray,
        X_c: HPolytope,
        ts: TubeSet,
        face_steps: NDArray[np.bool_] | None = None,
    ) -> HPolytope:
        """``X_c`` with the faces the current state violates relaxed (``recovery_speed``).

        The violation of face ``j`` is ``max_k H_j (p - R_0 c_Z) - b_tight[k, j]`` over the
        constrained steps ``k`` (those where the face is active, see ``face_steps`` of
        :meth:`solve`), with ``p`` the perceived position and ``R_0 c_Z`` the tube centre
        (global frame): the amount by which standing still violates the tightened constraint.
        Faces with no violation are unchanged (the region is ``X_c`` itself if none is
        violated).
        """
        N = self.config.horizon
        steps = np.arange(0 if self.robust else 1, N + 1)
        zero = np.zeros(N_U)
        tc = tighten_constraints(X_c.A, X_c.b, ts.Z_local, xr[:, 3], self.config, zero, zero, steps)
        th = float(xr[0, 3])
        cz = np.asarray(ts.Z_local.center, dtype=float)
        c, s = math.cos(th), math.sin(th)
        p = x0[:2] - np.array([c * cz[0] - s * cz[1], s * cz[0] + c * cz[1]])
        viol = (X_c.A @ p)[None, :] - tc.b_tight[steps]
        if face_steps is not None:
            viol = np.where(face_steps[steps], viol, -np.inf)
        delta = np.maximum(viol.max(axis=0), 0.0)
        if not np.any(delta > 0.0):
            return X_c
        return HPolytope(X_c.A, X_c.b + delta + 1e-6 * (delta > 0.0))

    def _tube_kernel_data(self, ts: TubeSet) -> _KernelData:
        """Constants of the compiled assembly for ``ts`` (computed once per cached tube)."""
        kd = self._kernel_data.get(id(ts))
        if kd is not None and kd.tube is ts and kd.config is self.config:
            return kd
        cfg = self.config
        Zc = np.ascontiguousarray(ts.Z_local.center, dtype=np.float64)
        Zg = np.ascontiguousarray(ts.Z_local.generators, dtype=np.float64)
        Gi = (
            np.ascontiguousarray(ts.G_init, dtype=np.float64) if self.robust else np.zeros((N_X, 0))
        )
        v_bounds, dtheta_bounds, spread_lo, spread_hi = tube_bounds(Zc, Zg, cfg)
        u_lo = cfg.u_lo - ts.KZ_lo
        u_hi = cfg.u_hi - ts.KZ_hi
        prm = np.zeros(N_PRM)
        prm[P_DT] = cfg.dt
        prm[P_L] = self.model.wheelbase
        prm[P_TTS] = cfg.target_tracking_scale
        prm[P_XI] = cfg.xi_regularization
        prm[P_Q : P_Q + 4] = np.diag(self._Qloc)
        prm[P_R : P_R + 2] = np.diag(self._Rloc)
        prm[P_WT : P_WT + 2] = np.diag(self._Wt)
        prm[P_PE : P_PE + 2] = cfg.perception_error
        prm[P_SPREAD_LO] = spread_lo
        prm[P_SPREAD_HI] = spread_hi
        prm[P_LEN] = cfg.car_length
        prm[P_WID] = cfg.car_width
        prm[P_V_LO], prm[P_V_HI] = v_bounds
        prm[P_DTH_LO], prm[P_DTH_HI] = dtheta_bounds
        prm[P_U_LO : P_U_LO + 2] = u_lo
        prm[P_U_HI : P_U_HI + 2] = u_hi
        kd = _KernelData(
            config=cfg,
            tube=ts,
            Zc=Zc,
            Zg=Zg,
            Gi=Gi,
            P_loc=np.ascontiguousarray(ts.lqr.P_loc, dtype=np.float64),
            K_loc=np.ascontiguousarray(ts.lqr.K_loc, dtype=np.float64),
            prm=prm,
            v_bounds=v_bounds,
            dtheta_bounds=dtheta_bounds,
            u_lo=u_lo,
            u_hi=u_hi,
        )
        if len(self._kernel_data) > 2 * cfg.cache_size + 8:
            self._kernel_data.clear()
        self._kernel_data[id(ts)] = kd
        return kd

    def _assemble(
        self,
        x0: FloatArray,
        xr: FloatArray,
        ur: FloatArray,
        X_c: HPolytope,
        ts: TubeSet,
        u_target: ArrayLike | None,
        terminal_set: HPolytope | None,
        state_sets: Mapping[int, HPolytope] | None,
        lookahead: bool = False,
        face_steps: NDArray[np.bool_] | None = None,
    ) -> TightenedConstraints:
        cfg = self.config
        N = cfg.horizon
        nu = N * N_U
        kd = self._tube_kernel_data(ts)
        m = kd.Gi.shape[1]
        nz = nu + m
        extra: list[tuple[int, HPolytope]] = []
        if state_sets:
            extra.extend((int(k), P) for k, P in state_sets.items())
        if terminal_set is not None:
            extra.append((N, terminal_set))
        for k, P in extra:
            if not (0 <= k <= N) or P.dim != N_X:
                raise ValueError(f"state set for step {k} must be a 4-D HPolytope, k in 0..{N}")
        n_extra = sum(P.n_constraints for _, P in extra)
        if lookahead:
            n_extra += N * X_c.n_constraints
        if u_target is not None:
            ut = np.asarray(u_target, dtype=np.float64).reshape(N_U)
        else:
            ut = self._no_target
        n_c = X_c.n_constraints
        n_steps = N + 1 if self.robust else N
        nrow = n_steps * (n_c + 4)
        ws = self._ws
        ws.ensure(nz, nrow + n_extra)
        buf = self._buf
        if buf.S.shape != (N + 1, N_X, nz):
            buf.S = np.zeros((N + 1, N_X, nz))
        if buf.s.shape != (N + 1, N_X):
            buf.s = np.zeros((N + 1, N_X))
            buf.lin = np.zeros((N, 16))
        S, s = buf.S, buf.s
        margin_Z = np.empty((N + 1, n_c))
        margin_F = np.empty((N + 1, n_c))
        b_tight = np.empty((N + 1, n_c))
        margin_N = np.empty(n_c)
        # Linearization along the reference, condensing, cost, tightening and constraint rows
        # (dx_k = S_k z + s_k; rows C dx_k <= d_k for all constrained steps), one compiled pass.
        assemble_kernel(
            x0,
            xr,
            ur,
            np.ascontiguousarray(X_c.A, dtype=np.float64),
            np.ascontiguousarray(X_c.b, dtype=np.float64),
            ut,
            u_target is not None,
            self.robust,
            kd.Zc,
            kd.Zg,
            kd.Gi,
            kd.P_loc,
            kd.K_loc,
            kd.prm,
            buf.lin,
            ws.P,
            ws.q,
            ws.G,
            ws.h,
            ws.lb,
            ws.ub,
            S,
            s,
            margin_Z,
            margin_N,
            margin_F,
            b_tight,
        )
        k0 = 0 if self.robust else 1
        if face_steps is not None:
            # inactive faces: the row 0 <= 1 (always satisfied, never active); face j of step
            # k is row (k - k0) (n_c + 4) + j, i.e. flat index i = (k - k0) n_c + j plus 4 per
            # step before it
            flat = np.flatnonzero(~face_steps[k0:])
            off = flat + 4 * (flat // n_c)
            ws.G[off] = 0.0
            ws.h[off] = 1.0
            b_tight[~face_steps] = np.inf
        row = nrow
        for k, P in extra:
            p = P.n_constraints
            np.matmul(P.A, S[k], out=ws.G[row : row + p])
            ws.h[row : row + p] = P.b - P.A @ (xr[k] + s[k])
            row += p
        if lookahead:
            row = self._lookahead_rows(row, X_c, xr, S, s, kd, margin_N, margin_F, face_steps)
        self._S_view, self._s_view = S, s
        return TightenedConstraints(
            steps=np.arange(k0, N + 1),
            H=X_c.A,
            b=X_c.b,
            b_tight=b_tight,
            margin_Z=margin_Z,
            margin_N=margin_N,
            margin_F=margin_F,
            v_bounds=kd.v_bounds.copy(),
            dtheta_bounds=kd.dtheta_bounds.copy(),
            u_lo=kd.u_lo.copy(),
            u_hi=kd.u_hi.copy(),
        )

    def _lookahead_rows(
        self,
        row: int,
        X_c: HPolytope,
        xr: FloatArray,
        S: FloatArray,
        s: FloatArray,
        kd: _KernelData,
        margin_N: FloatArray,
        margin_F: FloatArray,
        face_steps: NDArray[np.bool_] | None = None,
    ) -> int:
        """Write the drift look-ahead rows of steps ``1..N`` from ``row``; return the next row.

        Face ``j`` at step ``k``: ``H_j (p + T v_k (theta - theta_k) n_k) <= b_j - margin_N[j] -
        margin_F[k, j] - h_Z(d)`` for every state ``(p, theta)`` of the tube around the nominal
        one, with ``n_k = (-sin theta_k, cos theta_k)``, ``v_k``, ``theta_k`` the reference's,
        and ``d = (H_j R_k, 0, T v_k H_j n_k)`` the direction in the heading frame (its exact
        support on ``Z``). On ``dx_k = S_k z + s_k`` (see :attr:`MPCConfig.lookahead_time`).
        """
        ws = self._ws
        T = self.config.lookahead_time
        N = self.config.horizon
        A = np.ascontiguousarray(X_c.A, dtype=np.float64)
        n_c = A.shape[0]
        # all steps k = 1..N at once, shape (N, n_c[, ...]); the elementwise operations and the
        # reductions are those of the per-step formulas (the same floating-point results)
        th = xr[1:, 3].tolist()
        c = np.array([math.cos(t) for t in th])
        sn = np.array([math.sin(t) for t in th])
        reach = T * np.maximum(xr[1:, 2], 0.0)
        G = ws.G[row : row + N * n_c].reshape(N, n_c, -1)
        np.matmul(A, S[1:, :2], out=G)
        p = xr[1:, :2] + s[1:, :2]
        M = np.matmul(A, p[:, :, None])[:, :, 0]
        # the direction, its support on Z, G += dth S_k[3] and h, entrywise (lookahead_kernel)
        lookahead_kernel(
            A,
            np.ascontiguousarray(X_c.b, dtype=np.float64),
            c,
            sn,
            reach,
            kd.Zc,
            kd.Zg,
            margin_N,
            margin_F[1:],
            np.ascontiguousarray(S[1:, 3]),
            np.ascontiguousarray(s[1:, 3]),
            np.ascontiguousarray(M),
            G,
            ws.h[row : row + N * n_c].reshape(N, n_c),
        )
        if face_steps is not None:
            off = row + np.flatnonzero(~face_steps[1:])
            ws.G[off] = 0.0
            ws.h[off] = 1.0
        return row + N * n_c

    def _clip_input(self, u_raw: FloatArray) -> tuple[FloatArray, bool]:
        """``clip(u_raw, U)`` and whether ``u_raw`` was in ``U`` to 1e-6 (false if not a number)."""
        lo, hi = self._u_bounds
        u0, u1 = float(u_raw[0]), float(u_raw[1])
        excess = max(0.0, lo[0] - u0, lo[1] - u1, u0 - hi[0], u1 - hi[1])
        in_bounds = excess <= 1e-6 and u0 == u0 and u1 == u1
        return np.clip(u_raw, self._u_lo, self._u_hi), in_bounds

    def _extract(
        self,
        z: FloatArray,
        x0: FloatArray,
        xr: FloatArray,
        ur: FloatArray,
        ts: TubeSet,
        timings: dict[str, float],
        cons: TightenedConstraints,
    ) -> MPCSolution:
        cfg = self.config
        N = cfg.horizon
        nu = N * N_U
        dX = self._S_view @ z + self._s_view
        xbar = xr + dX
        ubar = ur + z[:nu].reshape(N, N_U)
        T0 = heading_frame(xr[0, 3])
        K = ts.lqr.K_loc @ T0  # = ts.lqr.global_gain(theta_ref_0)
        u_raw = ubar[0] + K @ (x0 - xbar[0])
        u, in_bounds = self._clip_input(u_raw)
        ws = self._ws
        cost = float(0.5 * z @ ws.P @ z + ws.q @ z)
        self._plan = _Plan(ubar=ubar.copy(), xbar=xbar.copy())
        return MPCSolution(
            u=u,
            ubar=ubar,
            xbar=xbar,
            status="ok",
            timings=timings,
            Z=ts.Z_local.linear_map(T0.T),
            Z_local=ts.Z_local,
            K=K,
            W=ts.W_local if self.robust else None,
            constraints=cons,
            u_in_bounds=in_bounds,
            cost=cost,
            solver=cfg.solver,
            tube=ts,
        )

    def _fallback(
        self,
        x0: FloatArray,
        xr: FloatArray,
        ts: TubeSet,
        timings: dict[str, float],
        cons: TightenedConstraints | None,
        shift: bool = True,
    ) -> MPCSolution:
        cfg = self.config
        N = cfg.horizon
        T0 = heading_frame(xr[0, 3])
        K = ts.lqr.K_loc @ T0  # = ts.lqr.global_gain(theta_ref_0)
        timings.setdefault("assembly_s", 0.0)
        timings.setdefault("solve_s", 0.0)
        plan = self._plan
        status: Status
        if shift and plan is not None and plan.used + 1 < N:
            plan.used += 1
            j = plan.used
            ubar = np.vstack([plan.ubar[j:], np.repeat(plan.ubar[-1:], j, axis=0)])
            xbar = np.vstack([plan.xbar[j:], np.repeat(plan.xbar[-1:], j, axis=0)])
            u_raw = ubar[0] + K @ (x0 - xbar[0])
            status = "fallback"
        else:
            if shift:
                self._plan = None
            dx = x0 - xr[0]
            e_lat = -np.sin(xr[0, 3]) * dx[0] + np.cos(xr[0, 3]) * dx[1]
            delta = cfg.fallback_heading_gain * float(wrap_angle(xr[0, 3] - x0[3])) - np.arctan2(
                cfg.fallback_lateral_gain * e_lat, max(float(x0[2]), 1.0)
            )
            u_raw = np.array([cfg.a_min, delta])
            ubar = np.repeat(u_raw[None, :], N, axis=0)
            xbar = xr.copy()
            status = "infeasible"
        u_raw = np.where(np.isfinite(u_raw), u_raw, np.array([cfg.a_min, 0.0]))
        u, in_bounds = self._clip_input(u_raw)
        return MPCSolution(
            u=u,
            ubar=ubar,
            xbar=xbar,
            status=status,
            timings=timings,
            Z=ts.Z_local.linear_map(T0.T),
            Z_local=ts.Z_local,
            K=K,
            W=ts.W_local if self.robust else None,
            constraints=cons,
            u_in_bounds=in_bounds,
            cost=float("nan"),
            solver=cfg.solver,
            tube=ts,
        )


class NominalMPC(_LTVMPC):
    """Nominal LTV MPC: the tube MPC's QP with ``Z = {0}`` and ``xbar_0 = x`` (``robust=False``).

    Parameters
    ----------
    config : MPCConfig, optional
    """

    robust = False


class TubeMPC(_LTVMPC):
    """Robust tube MPC (Mayne, Seron & Raković 2005) with a heading-frame LQR tube.

    ``solve(x, x_ref, u_ref, X_c, W, u_target=None, terminal_set=None, state_sets=None)``; see
    :meth:`_LTVMPC.solve` and the module docstring.

    Parameters
    ----------
    config : MPCConfig, optional
    """

    robust = True
