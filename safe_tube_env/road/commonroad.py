"""A reader of CommonRoad scenario files (XML formats 2018b and 2020a), standard library only.

CommonRoad (Althoff et al. 2017, https://commonroad.in.tum.de) is the motion-planning benchmark
format of the field: a lanelet network, the other road users with their recorded trajectories,
and planning problems. The official reader (``commonroad-io``) pins an old protobuf that
conflicts with this project's tensorboard and Ray, so this module reads the subset the
environment needs with :mod:`xml.etree.ElementTree`:

* the scenario attributes: ``benchmarkID``, ``commonRoadVersion``, ``timeStepSize`` (s), author,
  affiliation, source, date, and the tags (2018b: the ``tags`` attribute; 2020a: the children of
  ``scenarioTags``);
* lanelets: left and right bounds (polylines, m), predecessors, successors, the left and right
  neighbours with their driving direction (``same`` / ``opposite``), speed limit (2018b), lanelet
  types, line markings and one-way users (2020a);
* obstacles (2018b ``obstacle`` with ``role``; 2020a ``staticObstacle`` / ``dynamicObstacle``):
  type, shape (rectangles, circles, polygons, possibly several), initial state and the recorded
  trajectory;
* planning problems: the initial state and the goal states (position as shapes or lanelets, time
  interval, velocity and orientation intervals).

Every state value is an :class:`Interval` (an exact value is an interval of zero width), so
uncertain recordings (intervals and position rectangles, as in the 2018b motorway files) are kept
as written. Other top-level elements (traffic signs, traffic lights, intersections, location) are
listed in :attr:`Scenario.other_elements` but not parsed.

A malformed file raises :class:`ValueError` naming the file and the element path (for example
``lanelet[id=3]/leftBound/point[2]/x``).

Pure standard library and numpy; imports no gymnasium.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Union

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "FORMATS",
    "Circle",
    "DynamicObstacle",
    "Interval",
    "Lanelet",
    "PlanningProblem",
    "Polygon",
    "Rectangle",
    "Scenario",
    "Shape",
    "State",
    "read_scenario",
]

FORMATS: tuple[str, ...] = ("2018b", "2020a")
"""The CommonRoad XML versions this reader accepts."""

_STATE_VALUES = ("orientation", "velocity", "acceleration", "yawRate", "slipAngle")


@dataclass(frozen=True)
class Interval:
    """A closed interval ``[lo, hi]``; an exact value has ``lo == hi``."""

    lo: float
    hi: float

    @property
    def exact(self) -> bool:
        """Whether the interval is a single value."""
        return self.lo == self.hi

    @property
    def mid(self) -> float:
        """The midpoint (the value itself when exact)."""
        return self.lo if self.lo == self.hi else 0.5 * (self.lo + self.hi)

    def contains(self, value: float, tol: float = 0.0) -> bool:
        """Whether ``lo - tol <= value <= hi + tol``."""
        return self.lo - tol <= value <= self.hi + tol


@dataclass(frozen=True, eq=False)
class Rectangle:
    """A rectangle: ``length`` along ``orientation`` (rad), ``width`` across, about ``center``."""

    length: float
    width: float
    orientation: float = 0.0
    center: FloatArray = field(default_factory=lambda: np.zeros(2))

    def vertices(self) -> FloatArray:
        """Corners, counter-clockwise, shape (4, 2), m."""
        c, s = math.cos(self.orientation), math.sin(self.orientation)
        hl, hw = 0.5 * self.length, 0.5 * self.width
        local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
        rot = np.array([[c, -s], [s, c]])
        return np.asarray(local @ rot.T + self.center, dtype=float)


@dataclass(frozen=True, eq=False)
class Circle:
    """A disc of ``radius`` (m) about ``center`` (2,)."""

    radius: float
    center: FloatArray = field(default_factory=lambda: np.zeros(2))


@dataclass(frozen=True, eq=False)
class Polygon:
    """A simple polygon with ``vertices`` (n, 2), m, as written in the file."""

    vertices: FloatArray


Shape = Union[Rectangle, Circle, Polygon]  # noqa: UP007 (runtime alias for Python 3.10)


def shape_center(shape: Shape) -> FloatArray:
    """Centre of a shape, (2,), m (the vertex mean for a polygon)."""
    if isinstance(shape, Polygon):
        return np.asarray(shape.vertices.mean(axis=0), dtype=float)
    return np.asarray(shape.center, dtype=float)


@dataclass(frozen=True, eq=False)
class State:
    """One state of a road user or a goal region, as written in the file.

    Parameters
    ----------
    time_step : Interval
        Time step (integer values; multiply by :attr:`Scenario.time_step_size` for seconds).
    position : ndarray, shape (2,), or None
        The exact position (a ``point``), m; ``None`` when the position is a region or absent.
    position_shapes : tuple of Shape
        The position region (uncertain recordings, goal regions), m.
    position_lanelets : tuple of int
        Lanelet ids that form the position region (goal regions).
    orientation, velocity, acceleration, yaw_rate, slip_angle : Interval or None
        rad, m/s, m/s², rad/s, rad; ``None`` when absent.
    """

    time_step: Interval
    position: FloatArray | None = None
    position_shapes: tuple[Shape, ...] = ()
    position_lanelets: tuple[int, ...] = ()
    orientation: Interval | None = None
    velocity: Interval | None = None
    acceleration: Interval | None = None
    yaw_rate: Interval | None = None
    slip_angle: Interval | None = None

    @property
    def center(self) -> FloatArray:
        """The position (2,), m: the point, else the mean centre of the position shapes.

        Raises
        ------
        ValueError
            If the state has neither (a goal given only by lanelets or only by time).
        """
        if self.position is not None:
            return self.position
        if self.position_shapes:
            return np.mean([shape_center(s) for s in self.position_shapes], axis=0)
        raise ValueError("this state has no point or shape position")


@dataclass(frozen=True, eq=False)
class Lanelet:
    """A lanelet: a lane piece between two polylines.

    Parameters
    ----------
    id : int
    left, right : ndarray, shape (n, 2)
        Left and right bounds in the driving direction, m (the same number of points).
    predecessors, successors : tuple of int
        Lanelet ids.
    adjacent_left, adjacent_right : int or None
        Neighbour lanelet ids.
    adjacent_left_same, adjacent_right_same : bool or None
        Whether that neighbour has the same driving direction (``drivingDir="same"``).
    speed_limit : float or None
        m/s (2018b files carry it on the lanelet).
    lanelet_types : tuple of str
    line_marking_left, line_marking_right : str or None
    user_one_way : tuple of str
    """

    id: int
    left: FloatArray
    right: FloatArray
    predecessors: tuple[int, ...] = ()
    successors: tuple[int, ...] = ()
    adjacent_left: int | None = None
    adjacent_left_same: bool | None = None
    adjacent_right: int | None = None
    adjacent_right_same: bool | None = None
    speed_limit: float | None = None
    lanelet_types: tuple[str, ...] = ()
    line_marking_left: str | None = None
    line_marking_right: str | None = None
    user_one_way: tuple[str, ...] = ()

    @property
    def center(self) -> FloatArray:
        """Centre polyline, the mean of the two bounds, shape (n, 2), m."""
        return np.asarray(0.5 * (self.left + self.right), dtype=float)

    @property
    def polygon(self) -> FloatArray:
        """Outline: the left bound then the right bound reversed, shape (2n, 2), m."""
        return np.concatenate((self.left, self.right[::-1]))


@dataclass(frozen=True, eq=False)
class DynamicObstacle:
    """A road user (``role`` ``"dynamic"``) or a static obstacle (``role`` ``"static"``).

    Parameters
    ----------
    id : int
    role : {"static", "dynamic"}
    type : str
        ``car``, ``truck``, ``bus``, ``motorcycle``, ``parkedVehicle``, ``unknown``, ...
    shape : tuple of Shape
        Footprint in the obstacle's own frame (centre at its state's position, x along its
        orientation), m.
    initial_state : State
    trajectory : tuple of State
        The recorded states after the initial one (empty for a static obstacle).
    """

    id: int
    role: str
    type: str
    shape: tuple[Shape, ...]
    initial_state: State
    trajectory: tuple[State, ...] = ()

    @property
    def states(self) -> tuple[State, ...]:
        """The initial state followed by the trajectory."""
        return (self.initial_state, *self.trajectory)


@dataclass(frozen=True, eq=False)
class PlanningProblem:
    """The ego's task: its initial state and the goal states (reaching any one suffices)."""

    id: int
    initial_state: State
    goals: tuple[State, ...]


@dataclass(frozen=True, eq=False)
class Scenario:
    """A CommonRoad scenario file.

    Parameters
    ----------
    benchmark_id : str
        The ``benchmarkID`` attribute.
    version : {"2018b", "2020a"}
    time_step_size : float
        s per time step.
    tags : tuple of str
    lanelets : dict of int to Lanelet
    obstacles : tuple of DynamicObstacle
        Static and dynamic, in file order.
    planning_problems : tuple of PlanningProblem
    author, affiliation, source, date : str
    other_elements : tuple of str
        Tags of the top-level elements that were not parsed, once each, in file order.
    path : str
        The file read.
    """

    benchmark_id: str
    version: str
    time_step_size: float
    tags: tuple[str, ...]
    lanelets: dict[int, Lanelet]
    obstacles: tuple[DynamicObstacle, ...]
    planning_problems: tuple[PlanningProblem, ...]
    author: str = ""
    affiliation: str = ""
    source: str = ""
    date: str = ""
    other_elements: tuple[str, ...] = ()
    path: str = ""


# ------------------------------------------------------------------------------------- parsing
class _Ctx:
    """The file name, for error messages."""

    def __init__(self, path: str) -> None:
        self.path = path

    def error(self, where: str, what: str) -> ValueError:
        return ValueError(f"{self.path}: malformed CommonRoad element <{where}>: {what}")


def _label(elem: ET.Element, index: int | None = None) -> str:
    ident = elem.get("id")
    if ident is not None:
        return f"{elem.tag}[id={ident}]"
    if index is not None:
        return f"{elem.tag}[{index}]"
    return elem.tag


def _child(ctx: _Ctx, elem: ET.Element, tag: str, where: str) -> ET.Element:
    c = elem.find(tag)
    if c is None:
        raise ctx.error(where, f"missing child <{tag}>")
    return c


def _float(ctx: _Ctx, elem: ET.Element | None, where: str) -> float:
    if elem is None:
        raise ctx.error(where, "missing")
    text = (elem.text or "").strip()
    try:
        value = float(text)
    except ValueError:
        raise ctx.error(where, f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ctx.error(where, f"expected a finite number, got {text!r}")
    return value


def _int_attr(ctx: _Ctx, elem: ET.Element, name: str, where: str) -> int:
    raw = elem.get(name)
    if raw is None:
        raise ctx.error(where, f"missing attribute {name!r}")
    try:
        return int(raw)
    except ValueError:
        raise ctx.error(where, f"attribute {name}={raw!r} is not an integer") from None


def _point(ctx: _Ctx, elem: ET.Element, where: str) -> FloatArray:
    return np.array(
        [
            _float(ctx, elem.find("x"), f"{where}/x"),
            _float(ctx, elem.find("y"), f"{where}/y"),
        ]
    )


def _polyline(ctx: _Ctx, elem: ET.Element, where: str) -> FloatArray:
    pts = elem.findall("point")
    if len(pts) < 2:
        raise ctx.error(where, f"a bound needs at least 2 points, got {len(pts)}")
    return np.array([_point(ctx, p, f"{where}/point[{i}]") for i, p in enumerate(pts)])


def _interval(ctx: _Ctx, elem: ET.Element, where: str) -> Interval:
    exact = elem.find("exact")
    if exact is not None:
        v = _float(ctx, exact, f"{where}/exact")
        return Interval(v, v)
    lo_e, hi_e = elem.find("intervalStart"), elem.find("intervalEnd")
    if lo_e is None or hi_e is None:
        raise ctx.error(where, "needs <exact> or <intervalStart> and <intervalEnd>")
    lo = _float(ctx, lo_e, f"{where}/intervalStart")
    hi = _float(ctx, hi_e, f"{where}/intervalEnd")
    if lo > hi:
        raise ctx.error(where, f"intervalStart {lo} > intervalEnd {hi}")
    return Interval(lo, hi)


def _shapes(ctx: _Ctx, elem: ET.Element, where: str) -> tuple[Shape, ...]:
    out: list[Shape] = []
    for i, s in enumerate(elem):
        w = f"{where}/{s.tag}[{i}]"
        center_e = s.find("center")
        center = np.zeros(2) if center_e is None else _point(ctx, center_e, f"{w}/center")
        if s.tag == "rectangle":
            length = _float(ctx, s.find("length"), f"{w}/length")
            width = _float(ctx, s.find("width"), f"{w}/width")
            if length <= 0.0 or width <= 0.0:
                raise ctx.error(w, f"length and width must be positive, got {length}, {width}")
            ori_e = s.find("orientation")
            ori = 0.0 if ori_e is None else _float(ctx, ori_e, f"{w}/orientation")
            out.append(Rectangle(length, width, ori, center))
        elif s.tag == "circle":
            radius = _float(ctx, s.find("radius"), f"{w}/radius")
            if radius <= 0.0:
                raise ctx.error(w, f"radius must be positive, got {radius}")
            out.append(Circle(radius, center))
        elif s.tag == "polygon":
            pts = s.findall("point")
            if len(pts) < 3:
                raise ctx.error(w, f"a polygon needs at least 3 points, got {len(pts)}")
            out.append(
                Polygon(np.array([_point(ctx, p, f"{w}/point[{j}]") for j, p in enumerate(pts)]))
            )
        elif s.tag in ("lanelet", "point"):
            continue  # handled by the caller (position of a state)
        else:
            raise ctx.error(w, "unknown shape; valid shapes: rectangle, circle, polygon")
    return tuple(out)


def _state(ctx: _Ctx, elem: ET.Element, where: str, need_time: bool = True) -> State:
    time_e = elem.find("time")
    if time_e is None:
        if need_time:
            raise ctx.error(where, "missing child <time>")
        time = Interval(0.0, math.inf)
    else:
        time = _interval(ctx, time_e, f"{where}/time")
        if any(v != math.floor(v) for v in (time.lo, time.hi)):
            raise ctx.error(f"{where}/time", f"time steps must be integers, got {time}")
    position: FloatArray | None = None
    shapes: tuple[Shape, ...] = ()
    lanelets: tuple[int, ...] = ()
    pos_e = elem.find("position")
    if pos_e is not None:
        w = f"{where}/position"
        point_e = pos_e.find("point")
        if point_e is not None:
            position = _point(ctx, point_e, f"{w}/point")
        shapes = _shapes(ctx, pos_e, w)
        lanelets = tuple(
            _int_attr(ctx, ln, "ref", f"{w}/lanelet[{i}]")
            for i, ln in enumerate(pos_e.findall("lanelet"))
        )
        if position is None and not shapes and not lanelets:
            raise ctx.error(w, "needs a point, a shape or a lanelet reference")
    values: dict[str, Interval | None] = {}
    for tag in _STATE_VALUES:
        e = elem.find(tag)
        values[tag] = None if e is None else _interval(ctx, e, f"{where}/{tag}")
    return State(
        time_step=time,
        position=position,
        position_shapes=shapes,
        position_lanelets=lanelets,
        orientation=values["orientation"],
        velocity=values["velocity"],
        acceleration=values["acceleration"],
        yaw_rate=values["yawRate"],
        slip_angle=values["slipAngle"],
    )


def _shapes_without_point(ctx: _Ctx, elem: ET.Element, where: str) -> tuple[Shape, ...]:
    shapes = _shapes(ctx, elem, where)
    if not shapes:
        raise ctx.error(where, "needs at least one shape (rectangle, circle or polygon)")
    return shapes


def _refs(ctx: _Ctx, elem: ET.Element, tag: str, where: str) -> tuple[int, ...]:
    return tuple(
        _int_attr(ctx, e, "ref", f"{where}/{tag}[{i}]") for i, e in enumerate(elem.findall(tag))
    )


def _neighbour(ctx: _Ctx, elem: ET.Element, tag: str, where: str) -> tuple[int | None, bool | None]:
    e = elem.find(tag)
    if e is None:
        return None, None
    ref = _int_attr(ctx, e, "ref", f"{where}/{tag}")
    direction = e.get("drivingDir")
    if direction not in ("same", "opposite"):
        raise ctx.error(
            f"{where}/{tag}", f"drivingDir must be 'same' or 'opposite', got {direction!r}"
        )
    return ref, direction == "same"


def _lanelet(ctx: _Ctx, elem: ET.Element) -> Lanelet:
    where = _label(elem)
    ident = _int_attr(ctx, elem, "id", where)
    left_e = _child(ctx, elem, "leftBound", where)
    right_e = _child(ctx, elem, "rightBound", where)
    left = _polyline(ctx, left_e, f"{where}/leftBound")
    right = _polyline(ctx, right_e, f"{where}/rightBound")
    if left.shape != right.shape:
        raise ctx.error(
            where, f"left and right bounds differ in length ({len(left)} vs {len(right)} points)"
        )
    adj_l, same_l = _neighbour(ctx, elem, "adjacentLeft", where)
    adj_r, same_r = _neighbour(ctx, elem, "adjacentRight", where)
    limit_e = elem.find("speedLimit")
    speed_limit = None if limit_e is None else _float(ctx, limit_e, f"{where}/speedLimit")
    ml, mr = left_e.find("lineMarking"), right_e.find("lineMarking")
    return Lanelet(
        id=ident,
        left=left,
        right=right,
        predecessors=_refs(ctx, elem, "predecessor", where),
        successors=_refs(ctx, elem, "successor", where),
        adjacent_left=adj_l,
        adjacent_left_same=same_l,
        adjacent_right=adj_r,
        adjacent_right_same=same_r,
        speed_limit=speed_limit,
        lanelet_types=tuple((e.text or "").strip() for e in elem.findall("laneletType")),
        line_marking_left=None if ml is None else (ml.text or "").strip(),
        line_marking_right=None if mr is None else (mr.text or "").strip(),
        user_one_way=tuple((e.text or "").strip() for e in elem.findall("userOneWay")),
    )


def _obstacle(ctx: _Ctx, elem: ET.Element, role: str | None) -> DynamicObstacle:
    where = _label(elem)
    ident = _int_attr(ctx, elem, "id", where)
    if role is None:  # 2018b: <obstacle><role>
        role = (_child(ctx, elem, "role", where).text or "").strip()
    if role not in ("static", "dynamic"):
        raise ctx.error(f"{where}/role", f"role must be 'static' or 'dynamic', got {role!r}")
    kind = (_child(ctx, elem, "type", where).text or "").strip()
    shape = _shapes_without_point(ctx, _child(ctx, elem, "shape", where), f"{where}/shape")
    initial = _state(ctx, _child(ctx, elem, "initialState", where), f"{where}/initialState")
    if initial.position is None and not initial.position_shapes:
        raise ctx.error(f"{where}/initialState/position", "needs a point or a shape")
    traj: list[State] = []
    traj_e = elem.find("trajectory")
    if traj_e is not None:
        for i, s in enumerate(traj_e.findall("state")):
            st = _state(ctx, s, f"{where}/trajectory/state[{i}]")
            if st.position is None and not st.position_shapes:
                raise ctx.error(f"{where}/trajectory/state[{i}]/position", "missing")
            traj.append(st)
    return DynamicObstacle(ident, role, kind, shape, initial, tuple(traj))


def _planning_problem(ctx: _Ctx, elem: ET.Element) -> PlanningProblem:
    where = _label(elem)
    ident = _int_attr(ctx, elem, "id", where)
    initial = _state(ctx, _child(ctx, elem, "initialState", where), f"{where}/initialState")
    if initial.position is None:
        raise ctx.error(f"{where}/initialState/position", "the initial state needs a <point>")
    for tag in ("orientation", "velocity"):
        val = getattr(initial, tag)
        if val is None or not val.exact:
            raise ctx.error(f"{where}/initialState/{tag}", "needs an exact value")
    goals = tuple(
        _state(ctx, g, f"{where}/goalState[{i}]", need_time=False)
        for i, g in enumerate(elem.findall("goalState"))
    )
    if not goals:
        raise ctx.error(where, "missing child <goalState>")
    return PlanningProblem(ident, initial, goals)


def read_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read a CommonRoad XML file (2018b or 2020a).

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    Scenario

    Raises
    ------
    ValueError
        On a file that is not well-formed XML, is not a CommonRoad file, has an unsupported
        version (the message lists :data:`FORMATS`), or has a malformed element (the message
        names the file and the element path). ``FileNotFoundError`` if there is no such file.
    """
    name = os.fspath(path)
    ctx = _Ctx(name)
    try:
        root = ET.parse(name).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"{name}: not well-formed XML: {exc}") from None
    if root.tag != "commonRoad":
        raise ctx.error(root.tag, "the root element must be <commonRoad>")
    version = root.get("commonRoadVersion", "")
    if version not in FORMATS:
        raise ctx.error(
            "commonRoad", f"commonRoadVersion {version!r} is not supported; valid: {list(FORMATS)}"
        )
    raw_dt = root.get("timeStepSize")
    try:
        dt = float(raw_dt) if raw_dt is not None else math.nan
    except ValueError:
        dt = math.nan
    if not math.isfinite(dt) or dt <= 0.0:
        raise ctx.error("commonRoad", f"timeStepSize must be a positive number, got {raw_dt!r}")
    tags: list[str] = [t for t in root.get("tags", "").split() if t]
    lanelets: dict[int, Lanelet] = {}
    obstacles: list[DynamicObstacle] = []
    problems: list[PlanningProblem] = []
    other: list[str] = []
    for elem in root:
        tag = elem.tag
        if tag == "lanelet":
            ll = _lanelet(ctx, elem)
            if ll.id in lanelets:
                raise ctx.error(_label(elem), "duplicate lanelet id")
            lanelets[ll.id] = ll
        elif tag == "obstacle":
            obstacles.append(_obstacle(ctx, elem, None))
        elif tag == "staticObstacle":
            obstacles.append(_obstacle(ctx, elem, "static"))
        elif tag == "dynamicObstacle":
            obstacles.append(_obstacle(ctx, elem, "dynamic"))
        elif tag == "planningProblem":
            problems.append(_planning_problem(ctx, elem))
        elif tag == "scenarioTags":
            tags.extend(c.tag for c in elem)
        elif tag not in other:
            other.append(tag)
    for ll in lanelets.values():
        refs = [*ll.predecessors, *ll.successors, ll.adjacent_left, ll.adjacent_right]
        for ref in refs:
            if ref is not None and ref not in lanelets:
                raise ctx.error(_label_id("lanelet", ll.id), f"refers to unknown lanelet {ref}")
    for pp in problems:
        for i, goal in enumerate(pp.goals):
            for ref in goal.position_lanelets:
                if ref not in lanelets:
                    raise ctx.error(
                        f"planningProblem[id={pp.id}]/goalState[{i}]/position",
                        f"refers to unknown lanelet {ref}",
                    )
    return Scenario(
        benchmark_id=root.get("benchmarkID", ""),
        version=version,
        time_step_size=dt,
        tags=tuple(tags),
        lanelets=lanelets,
        obstacles=tuple(obstacles),
        planning_problems=tuple(problems),
        author=root.get("author", ""),
        affiliation=root.get("affiliation", ""),
        source=root.get("source", ""),
        date=root.get("date", ""),
        other_elements=tuple(other),
        path=name,
    )


def _label_id(tag: str, ident: int) -> str:
    return f"{tag}[id={ident}]"
