"""IRIS guarantees, checked exactly (polygon clipping) on thousands of random scenes."""

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from safe_tube_env.geometry import Ellipsoid, HPolytope, IrisOptions, IrisRegion, iris

SCENES = Path(__file__).resolve().parent / "data" / "iris_scenes"
SCENE_NAMES = (
    "highway",
    "intersection",
    "random00",
    "random01",
    "random02",
    "random03",
    "random04",
)


# ----------------------------------------------------------------------------- independent truth
def clip(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """Sutherland–Hodgman of a vertex cycle (a point, segment or polygon) by {a x <= b}."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i - 1], poly[i]
        sp, sq = a @ p - b, a @ q - b
        if sq <= 0:
            if sp > 0:
                out.append(p + sp / (sp - sq) * (q - p))
            out.append(q)
        elif sp <= 0:
            out.append(p + sp / (sp - sq) * (q - p))
    return np.array(out).reshape(-1, 2)


def reaches_interior(obstacle: np.ndarray, P: HPolytope, tol: float = 1e-7) -> bool:
    """True iff conv(obstacle) meets {A x <= b - tol}: clip by every shrunk halfplane."""
    poly = obstacle
    for a, b in zip(P.A, P.b, strict=True):
        poly = clip(poly, a / np.linalg.norm(a), b / np.linalg.norm(a) - tol)
        if len(poly) == 0:
            return False
    return True


def ordered_hull(V: np.ndarray) -> np.ndarray:
    """Vertex cycle of conv(V) (scipy qhull; the extreme points of a collinear set; the point).

    Independent of the kernel's own hull; works for unordered and non-convex vertex lists.
    """
    U = np.unique(np.asarray(V, dtype=float), axis=0)
    if len(U) >= 3:
        span = U - U[0]
        if np.linalg.matrix_rank(span, tol=1e-12 * (1 + np.abs(U).max())) == 2:
            return np.asarray(U[ConvexHull(U).vertices])
    if len(U) >= 2:
        t = (U - U[0]) @ (U[-1] - U[0])
        return np.asarray(U[[int(np.argmin(t)), int(np.argmax(t))]])
    return U


def hull_intersects(points: np.ndarray, obstacle: np.ndarray) -> bool:
    """conv(points) ∩ conv(obstacle) != ∅ (LP feasibility, independent of the kernel)."""
    k1, k2 = len(points), len(obstacle)
    A_eq = np.zeros((3 + 1, k1 + k2))
    A_eq[0:2, :k1] = points.T
    A_eq[0:2, k1:] = -obstacle.T
    A_eq[2, :k1] = 1.0
    A_eq[3, k1:] = 1.0
    res = linprog(np.zeros(k1 + k2), A_eq=A_eq, b_eq=[0, 0, 1, 1], bounds=[(0, None)] * (k1 + k2))
    return bool(res.status == 0)


def point_hits(p: np.ndarray, o: np.ndarray, margin: float = 1e-6) -> bool:
    """p within ``margin`` of conv(o) (brute force over edges of the angle-sorted cycle)."""
    cyc = ordered_hull(o)
    n = len(cyc)
    if n >= 3:
        e = np.roll(cyc, -1, axis=0) - cyc
        cr = e[:, 0] * (p[1] - cyc[:, 1]) - e[:, 1] * (p[0] - cyc[:, 0])
        if np.all(cr >= 0) or np.all(cr <= 0):
            return True
    for i in range(n):
        a, b = cyc[i - 1], cyc[i]
        ab = b - a
        t = 0.0 if ab @ ab == 0 else np.clip((p - a) @ ab / (ab @ ab), 0, 1)
        if np.linalg.norm(p - (a + t * ab)) <= margin:
            return True
    return False


def check_region(
    obstacles: Sequence[ArrayLike],
    seed: ArrayLike,
    domain: HPolytope,
    required: ArrayLike,
    region: IrisRegion,
    tol: float = 1e-7,
) -> None:
    P = region.polytope
    assert P.contains(np.asarray(seed), tol=tol)
    V = region.vertices
    assert len(V) >= 3 and region.area > 0
    assert np.all(domain.contains(V, tol=tol))  # inside the domain
    np.testing.assert_allclose(P.area(), region.area, rtol=1e-6, atol=1e-6)
    for i, o in enumerate(obstacles):
        assert not reaches_interior(ordered_hull(np.asarray(o, float)), P, tol), f"obstacle {i}"
    # the ellipse is inscribed
    E = region.ellipse
    assert np.all(E.support(P.A) <= P.b + tol)
    R = np.asarray(required, float).reshape(-1, 2)
    k = region.n_required_kept
    assert np.all(P.contains(R[:k], tol=tol))
    if region.status.startswith("conflict"):
        j = int(region.status.split(":")[1])
        assert j == k < len(R)
        pts = np.vstack([seed, R[: j + 1]])
        if region.conflicting_obstacles:
            for i in region.conflicting_obstacles:
                assert hull_intersects(pts, np.asarray(obstacles[i], float))
        else:
            assert not domain.contains(R[j], tol=1e-9)
    else:
        assert k == len(R)


def random_scene(
    rng: np.random.Generator,
) -> tuple[list[np.ndarray], np.ndarray, HPolytope, np.ndarray] | None:
    W, H = rng.uniform(10, 60), rng.uniform(6, 30)
    domain = HPolytope.from_box([-W, -H], [W, H])
    if rng.random() < 0.3:  # rotated / extra rows
        ang = rng.uniform(0, 2 * np.pi)
        a = np.array([np.cos(ang), np.sin(ang)])
        domain = domain.intersection(HPolytope(a[None], [rng.uniform(0.3, 1.0) * max(W, H)]))
    obstacles = []
    for _ in range(int(rng.integers(0, 18))):
        c = rng.uniform([-W * 1.1, -H * 1.1], [W * 1.1, H * 1.1])
        kind = rng.random()
        if kind < 0.6:
            hl, hw, th = rng.uniform(0.5, 3), rng.uniform(0.3, 1.5), rng.uniform(0, np.pi)
            R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
            o = c + np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]) @ R.T
        elif kind < 0.8:
            o = c + rng.normal(size=(3, 2)) * 1.5
        elif kind < 0.93:
            o = c + np.array([[0.0, 0.0], rng.normal(size=2) * 2])  # segment
        else:
            o = c[None, :]  # point
        obstacles.append(o)
    # seed: rejection-sample a point in the domain clear of all obstacles
    for _ in range(200):
        seed = rng.uniform([-W, -H], [W, H])
        if domain.contains(seed, tol=-1e-6) and not any(point_hits(seed, o) for o in obstacles):
            break
    else:
        return None
    required = seed + np.cumsum(rng.normal(size=(int(rng.integers(0, 5)), 2)) * 2.0, axis=0)
    return obstacles, seed, domain, required


def test_random_scenes_exact_guarantees() -> None:
    rng = np.random.default_rng(2024)
    n_done = n_conflict = 0
    for _ in range(2000):
        sc = random_scene(rng)
        if sc is None:
            continue
        obstacles, seed, domain, required = sc
        region = iris(obstacles, seed, domain, required)
        check_region(obstacles, seed, domain, required, region)
        n_done += 1
        n_conflict += region.status.startswith("conflict")
    assert n_done > 1900
    assert n_conflict > 20  # the generator does exercise the conflict path


def test_anchor_scenes() -> None:
    # every scene is named: a missing file fails here (read_text raises), it is not skipped
    found = sorted(f.stem for f in SCENES.glob("*.json"))
    assert found == sorted(SCENE_NAMES), f"IRIS scenes in {SCENES}: {found}"
    for name in SCENE_NAMES:
        sc = json.loads((SCENES / f"{name}.json").read_text())
        dom = HPolytope(sc["domain"]["A"], sc["domain"]["b"])
        req = sc.get("required_points", [])
        region = iris(sc["obstacles"], sc["seed"], dom, req)
        check_region(sc["obstacles"], sc["seed"], dom, req, region)
        assert region.status == "ok"
        assert region.area > 100.0


def test_empty_obstacles_returns_domain_with_mvie() -> None:
    dom = HPolytope.from_box([-4.0, -1.0], [4.0, 1.0])
    region = iris([], [0.5, 0.2], dom)
    assert region.area == pytest.approx(16.0)
    np.testing.assert_allclose(region.ellipse.C, np.diag([4.0, 1.0]), atol=1e-2)
    assert region.polytope.n_constraints == 4


def test_bad_inputs() -> None:
    dom = HPolytope.from_box([-10.0, -10.0], [10.0, 10.0])
    box = np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]])
    with pytest.raises(ValueError, match="inside"):
        iris([box], [2.0, 2.0], dom)
    with pytest.raises(ValueError, match="inside"):  # on the boundary
        iris([box], [1.0, 2.0], dom)
    with pytest.raises(ValueError, match="outside the domain"):
        iris([box], [20.0, 0.0], dom)
    with pytest.raises(ValueError, match="finite"):
        iris([box + np.nan], [0.0, 0.0], dom)
    with pytest.raises(ValueError, match="finite"):
        iris([box], [0.0, np.inf], dom)
    with pytest.raises(ValueError, match="bounded"):
        iris([box], [0.0, 0.0], HPolytope([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], [1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        iris([np.zeros((0, 2))], [0.0, 0.0], dom)
    with pytest.raises(ValueError, match="shape"):
        iris([box], [0.0, 0.0, 0.0], dom)
    with pytest.raises(ValueError):
        IrisOptions(max_iterations=0)


def test_degenerate_nonconvex_and_crossing_obstacles() -> None:
    dom = HPolytope.from_box([-10.0, -5.0], [10.0, 5.0])
    seg = np.array([[2.0, -3.0], [2.0, 3.0]])
    pt = np.array([[-3.0, 0.5]])
    collinear = np.array([[0.0, 2.0], [1.0, 2.0], [0.5, 2.0]])
    crossing = np.array([[5.0, 3.0], [7.0, 3.0], [7.0, 8.0], [5.0, 8.0]])  # sticks out of domain
    obstacles = [seg, pt, collinear, crossing]
    region = iris(obstacles, [0.0, 0.0], dom)
    check_region(obstacles, [0.0, 0.0], dom, [], region)
    P = region.polytope
    # the segment and the point are outside the open region
    for p in np.linspace(seg[0], seg[1], 50):
        assert np.max(P.A @ p - P.b) >= -1e-9
    assert np.max(P.A @ pt[0] - P.b) >= -1e-9
    # a non-convex, unordered vertex list is treated as its convex hull
    star = np.array([[3.0, 0.0], [1.0, 1.0], [0.0, 3.0], [-1.0, 1.0], [-3.0, 0.0], [0.0, -3.0]])
    star = star * 0.5 + [5.0, 0.0]
    rng = np.random.default_rng(0)
    shuffled = star[rng.permutation(len(star))]
    r1 = iris([shuffled], [-5.0, 0.0], dom)
    hull = star[[0, 2, 4, 5]]
    r2 = iris([hull], [-5.0, 0.0], dom)
    np.testing.assert_allclose(r1.polytope.A, r2.polytope.A)
    np.testing.assert_allclose(r1.area, r2.area)


def test_required_points_kept_by_moved_lines_and_conflicts() -> None:
    dom = HPolytope.from_box([-20.0, -6.0], [40.0, 6.0])
    car = np.array([[6.0, 0.6], [10.0, 0.6], [10.0, 2.6], [6.0, 2.6]])
    req = np.array([[4.0, 0.0], [8.0, 0.0], [12.0, 0.2], [16.0, 0.5]])
    region = iris([car], [0.0, 0.0], dom, req)
    check_region([car], [0.0, 0.0], dom, req, region)
    assert region.status == "ok" and region.n_required_kept == 4
    # now a blocking obstacle: the third required point sits inside it
    blocker = np.array([[11.0, -1.0], [13.0, -1.0], [13.0, 1.0], [11.0, 1.0]])
    region = iris([car, blocker], [0.0, 0.0], dom, req)
    check_region([car, blocker], [0.0, 0.0], dom, req, region)
    assert region.status == "conflict:2"
    assert region.conflicting_obstacles == (1,)
    assert region.n_required_kept == 2
    # a required point outside the domain
    region = iris([car], [0.0, 0.0], dom, [[4.0, 0.0], [4.0, 50.0]])
    assert region.status == "conflict:1" and region.conflicting_obstacles == ()


def test_warm_start_and_max_iterations() -> None:
    sc = json.loads((SCENES / "random00.json").read_text())
    dom = HPolytope(sc["domain"]["A"], sc["domain"]["b"])
    cold = iris(sc["obstacles"], sc["seed"], dom)
    warm = iris(sc["obstacles"], sc["seed"], dom, options=IrisOptions(warm_start=cold.ellipse))
    check_region(sc["obstacles"], sc["seed"], dom, [], warm)
    assert warm.iterations <= cold.iterations
    assert warm.area >= 0.9 * cold.area
    one = iris(sc["obstacles"], sc["seed"], dom, options=IrisOptions(max_iterations=1))
    assert one.status == "max_iterations" and one.iterations == 1
    check_region(sc["obstacles"], sc["seed"], dom, [], one)
    # a warm start whose center lies in an obstacle is ignored, not trusted
    bad = Ellipsoid(np.eye(2) * 50.0, np.mean(np.asarray(sc["obstacles"][0]), axis=0))
    r = iris(sc["obstacles"], sc["seed"], dom, options=IrisOptions(warm_start=bad))
    check_region(sc["obstacles"], sc["seed"], dom, [], r)


@settings(max_examples=150, deadline=None)
@given(
    st.floats(-9.0, 9.0),
    st.floats(-4.0, 4.0),
    st.floats(1e-9, 1e-2),
    st.floats(0.0, 2 * np.pi),
    st.integers(1, 4),
)
def test_seed_close_to_obstacles(sx: float, sy: float, gap: float, th: float, k: int) -> None:
    """Seeds a hair away from an obstacle, thin slivers, and many touching obstacles."""
    dom = HPolytope.from_box([-10.0, -5.0], [10.0, 5.0])
    seed = np.array([sx, sy])
    n = np.array([np.cos(th), np.sin(th)])
    t = np.array([-n[1], n[0]])
    obstacles = []
    for i in range(k):
        c = seed + n * (gap + 0.5) + t * (i - k / 2) * 0.7
        corners = [n * 0.5 + t * 0.3, n * 0.5 - t * 0.3, -n * 0.5 - t * 0.3, -n * 0.5 + t * 0.3]
        obstacles.append(c + np.array(corners))
    obstacles.append(seed - n * (gap + 1e-3) + np.outer([0.0, 1.0], t) * 1e-6)  # sliver segment
    region = iris(obstacles, seed, dom, [seed + t * 0.1])
    check_region(obstacles, seed, dom, [seed + t * 0.1], region, tol=1e-7)


# ----------------------------------------------------------------------------- hypothesis scenes
def seed_clearance(p: np.ndarray, o: np.ndarray) -> tuple[bool, float]:
    """(p inside conv(o), distance from p to the boundary of conv(o)), by brute force."""
    cyc = ordered_hull(o)
    n = len(cyc)
    inside = False
    if n >= 3:
        e = np.roll(cyc, -1, axis=0) - cyc
        cr = e[:, 0] * (p[1] - cyc[:, 1]) - e[:, 1] * (p[0] - cyc[:, 0])
        inside = bool(np.all(cr >= 0) or np.all(cr <= 0))
    dist = np.inf
    for i in range(n):
        a, b = cyc[i - 1], cyc[i]
        ab = b - a
        t = 0.0 if ab @ ab == 0 else np.clip((p - a) @ ab / (ab @ ab), 0, 1)
        dist = min(dist, float(np.linalg.norm(p - (a + t * ab))))
    return inside, dist


coord = st.floats(-1.2, 1.2)
size = st.floats(1e-3, 0.4)
rect = st.tuples(coord, coord, size, size, st.floats(0, np.pi)).map(
    lambda r: (
        np.array([r[0], r[1]])
        + np.array([[r[2], r[3]], [-r[2], r[3]], [-r[2], -r[3]], [r[2], -r[3]]])
        @ np.array([[np.cos(r[4]), np.sin(r[4])], [-np.sin(r[4]), np.cos(r[4])]])
    )
)
# unordered, possibly non-convex or collinear lists, segments and single points
cloud = st.tuples(coord, coord).flatmap(
    lambda c: st.lists(
        st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), min_size=1, max_size=7
    ).map(lambda pts: np.array(c) + np.array(pts))
)
obstacle_st = st.one_of(rect, rect, cloud)


@settings(max_examples=600, deadline=None)
@given(
    st.floats(5.0, 50.0),
    st.floats(3.0, 20.0),
    st.lists(obstacle_st, max_size=14),
    st.tuples(st.floats(-0.98, 0.98), st.floats(-0.98, 0.98)),
    st.lists(st.tuples(st.floats(-1.1, 1.1), st.floats(-1.1, 1.1)), max_size=4),
    st.one_of(st.none(), st.floats(0, 2 * np.pi)),
)
def test_hypothesis_scenes_exact_guarantees(
    W: float,
    H: float,
    unit_obstacles: list[np.ndarray],
    seed_uv: tuple[float, float],
    req_uv: list[tuple[float, float]],
    cut_angle: float | None,
) -> None:
    """Scenes drawn by hypothesis (obstacles in units of the domain size, crossing its boundary,
    degenerate, non-convex): either a correct error or an exactly obstacle-free region."""
    scale = np.array([W, H])
    domain = HPolytope.from_box(-scale, scale)
    if cut_angle is not None:
        a = np.array([np.cos(cut_angle), np.sin(cut_angle)])
        domain = domain.intersection(HPolytope(a[None], [0.6 * float(np.abs(a) @ scale)]))
    obstacles = [o * scale for o in unit_obstacles]
    seed = np.array(seed_uv) * scale
    required = np.array(req_uv).reshape(-1, 2) * scale
    margin = np.max(domain.A @ seed - domain.b)
    clear = [seed_clearance(seed, o) for o in obstacles]
    assume(abs(margin) > 1e-6 and all(d > 1e-6 for _, d in clear))
    if margin > 0:
        event("seed outside the domain")
        with pytest.raises(ValueError, match="outside the domain"):
            iris(obstacles, seed, domain, required)
        return
    if any(inside for inside, _ in clear):
        first = next(i for i, (inside, _) in enumerate(clear) if inside)
        event("seed inside an obstacle")
        with pytest.raises(ValueError, match=rf"inside .* obstacle {first}$"):
            iris(obstacles, seed, domain, required)
        return
    region = iris(obstacles, seed, domain, required)
    check_region(obstacles, seed, domain, required, region)
    event(f"region, status {region.status.split(':')[0]}")
    crossing = [
        o for o in obstacles if not np.all(domain.contains(o)) and np.any(domain.contains(o))
    ]
    if crossing:
        event("region with an obstacle crossing the domain boundary")


def test_more_bad_inputs_give_errors_or_statuses() -> None:
    dom = HPolytope.from_box([-10.0, -5.0], [10.0, 5.0])
    box = np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]])
    with pytest.raises(ValueError, match="empty interior"):  # flat domain
        iris([box], [0.0, 0.5], HPolytope.from_box([0.0, 0.0], [0.0, 1.0]))
    empty = HPolytope.from_box([0.0, 0.0], [1.0, 1.0]).intersection(
        HPolytope.from_box([2.0, 2.0], [3.0, 3.0])
    )
    with pytest.raises(ValueError, match="empty"):
        iris([box], [0.0, 0.0], empty)
    with pytest.raises(ValueError, match="2-D"):
        iris([box], [0.0, 0.0], HPolytope.from_box(-np.ones(3), np.ones(3)))
    with pytest.raises(ValueError, match="obstacle 0"):  # ragged vertex list
        iris([[[0.0, 1.0], [1.0]]], [0.0, 0.0], dom)
    with pytest.raises(ValueError, match="obstacle 1 must have shape"):
        iris([box, np.zeros((3, 3))], [0.0, 0.0], dom)
    with pytest.raises(ValueError, match="required_points must have shape"):
        iris([box], [0.0, 0.0], dom, [[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match="finite"):
        iris([box], [0.0, 0.0], dom, [[np.nan, 0.0]])
    # an obstacle covering the whole domain: the seed is inside it
    with pytest.raises(ValueError, match=r"inside .* obstacle 1"):
        iris([box, 3 * np.array([[-9.0, -9], [9, -9], [9, 9], [-9, 9]])], [0.0, 0.0], dom)
    # a required point on an obstacle's boundary is a conflict, named
    r = iris([box], [0.0, 0.0], dom, [[-1.0, 0.0], [1.0, 2.0], [0.0, -1.0]])
    assert r.status == "conflict:1" and r.conflicting_obstacles == (0,) and r.n_required_kept == 1
    check_region([box], [0.0, 0.0], dom, [[-1.0, 0.0], [1.0, 2.0], [0.0, -1.0]], r)
    # empty obstacle list: the domain itself; a required point outside it is still reported
    r = iris([], [0.0, 0.0], dom, [[0.0, 50.0]])
    assert r.status == "conflict:0" and r.area == pytest.approx(200.0)
    # obstacles entirely outside the domain are ignored; duplicate and near-coincident vertices
    far = box + 100.0
    dup = np.array([[1.0, 1.0]] * 5 + [[2.0, 2.0]])
    tiny = np.array([[-2.0, 1.0], [-2.0 + 1e-12, 1.0], [-2.0, 1.0 + 1e-12]])
    r = iris([far, dup, tiny], [0.0, 0.0], dom)
    check_region([far, dup, tiny], [0.0, 0.0], dom, [], r)
    # a seed on the domain boundary is allowed (the region is closed)
    r = iris([box], [10.0, 0.0], dom)
    check_region([box], [10.0, 0.0], dom, [], r)
    # far from the origin (1e5 m): same guarantees
    off = np.array([1e5, -2e5])
    sc = random_scene(np.random.default_rng(11))
    assert sc is not None
    obstacles, seed, domain, required = sc
    r = iris([o + off for o in obstacles], seed + off, domain.translate(off), required + off)
    check_region(
        [o + off for o in obstacles], seed + off, domain.translate(off), required + off, r, 1e-6
    )
