"""The arm's links in the plane, from the kinematics of :class:`sepa.robots.RobotModel`.

Every variant is a chain of ``cells`` rhombi of side ``2L`` (docs/domain/robots.md, "The
one-cell mechanism" and "Multi-cell manipulator"): with unit vectors ``u1 = (cos q1, sin q1)``,
``u2 = (cos q2, sin q2)`` the junctions are ``J_k = k·2L·(u1 + u2)`` (``J_0`` the base), cell k
has the side vertices ``J_k + 2L·u1`` and ``J_k + 2L·u2``, and the tip ``J_cells`` is exactly
``RobotModel.tip_position(q) = reach_m·(u1 + u2)``. The scissor cross-links of a multi-cell robot
are drawn as the two half-links they are on either side of their junction. ``2L`` is taken as
``reach_m / cells`` so the drawn tip is the model's tip; ``cells`` is ``reach_m / (2·half_length_m)``
(1 for every SEPA mode, 2 for the two-cell rig, n + 1 for a multi-cell robot). In the SEPA serial
mode the second coordinate is θ3 and the rhombus drawn is the serial arm with its parallel twin.

The view is published as a ``foxglove.SceneUpdate`` in JSON (the Foxglove 3D panel draws it,
seen from above): the measured arm and, thinner and grey, the arm at the reference angles.
Lengths in m, angles in rad.
"""

from __future__ import annotations

import math
from typing import Sequence

from sepa.robots import RobotModel

#: the frame every entity is drawn in: the base, x to the right, y up, z out of the plane
FRAME_ID = "sepa_base"

Point = tuple[float, float]
Segment = tuple[Point, Point]


def cell_count(model: RobotModel) -> int:
    """Rhombi in the chain: reach_m / (2 half_length_m), at least 1."""
    return max(1, round(model.reach_m / (2.0 * model.half_length_m)))


def link_segments(model: RobotModel, q: Sequence[float]) -> list[Segment]:
    """The links at joint angles ``q`` (rad) as segments ((x0, y0), (x1, y1)), m; the last
    segment ends at the tip."""
    n = cell_count(model)
    side = model.reach_m / n
    c1, s1, c2, s2 = math.cos(q[0]), math.sin(q[0]), math.cos(q[1]), math.sin(q[1])
    segments: list[Segment] = []
    for k in range(n):
        jx, jy = k * side * (c1 + c2), k * side * (s1 + s2)
        a = (jx + side * c1, jy + side * s1)
        b = (jx + side * c2, jy + side * s2)
        nxt = ((k + 1) * side * (c1 + c2), (k + 1) * side * (s1 + s2))
        segments += [((jx, jy), a), ((jx, jy), b), (b, nxt), (a, nxt)]
    return segments


def joints(model: RobotModel, q: Sequence[float]) -> list[Point]:
    """Every pin of the chain (base, junctions, side vertices, tip last), m."""
    segments = link_segments(model, q)
    tip = segments[-1][1]
    pts: list[Point] = []
    for seg in segments:
        for p in seg:
            if p not in pts and p != tip:
                pts.append(p)
    return [*pts, tip]


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _lines(segments: list[Segment], thickness_m: float, color: dict) -> dict:
    points = [{"x": x, "y": y, "z": 0.0} for seg in segments for (x, y) in seg]
    return {
        "type": 2,  # LINE_LIST: segments 0-1, 2-3, ...
        "pose": _IDENTITY_POSE,
        "thickness": thickness_m,
        "scale_invariant": False,
        "points": points,
        "color": color,
        "colors": [],
        "indices": [],
    }


def _entity(entity_id: str, stamp: dict, lines: list[dict], spheres: list[dict], texts: list[dict]) -> dict:
    return {
        "timestamp": stamp,
        "frame_id": FRAME_ID,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced by the next update with the same id
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": spheres,
        "cylinders": [],
        "lines": lines,
        "triangles": [],
        "texts": texts,
        "models": [],
    }


def scene_update(model: RobotModel, q: Sequence[float], q_ref: Sequence[float], log_time_ns: int, label: str) -> dict:
    """The ``foxglove.SceneUpdate`` (JSON form) of the arm at ``q`` and its reference ``q_ref``, rad.

    Entities ``arm`` (links, pins, tip label ``label``) and ``reference`` (links at ``q_ref``)."""
    stamp = {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000}
    scale = model.reach_m
    pin = 0.04 * scale
    spheres = [
        {
            "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": _IDENTITY_POSE["orientation"]},
            "size": {"x": pin, "y": pin, "z": pin},
            "color": _color(0.12, 0.47, 0.71),
        }
        for x, y in joints(model, q)
    ]
    tip = link_segments(model, q)[-1][1]
    text = {
        "pose": {
            "position": {"x": tip[0], "y": tip[1] + 2 * pin, "z": 0.0},
            "orientation": _IDENTITY_POSE["orientation"],
        },
        "billboard": True,
        "font_size": 14.0,
        "scale_invariant": True,
        "color": _color(0.0, 0.0, 0.0),
        "text": label,
    }
    arm = _entity(
        "arm", stamp, [_lines(link_segments(model, q), 0.02 * scale, _color(0.12, 0.47, 0.71))], spheres, [text]
    )
    ref = _entity(
        "reference", stamp, [_lines(link_segments(model, q_ref), 0.008 * scale, _color(0.5, 0.5, 0.5, 0.7))], [], []
    )
    return {"deletions": [], "entities": [arm, ref]}
