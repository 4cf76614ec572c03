"""Workspace of the multi-cell robot vs its inertia (docs/domain/studies.md#workspace, docs/domain/robots.md#geometry-and-kinematics).

The tip of an (n + 1)-cell robot lies at radius ``r = 4L(n + 1)|cos((θ2 − θ1)/2)|`` in the
direction φ = (θ1 + θ2)/2. On the rig's assembly branch ``0 < θ2 − θ1 < π`` every direction is
reachable, so the region is the open disc of radius 4L(n + 1): its rim (fully extended, θ2 = θ1)
and its centre (folded, θ2 − θ1 = π) are the singularities. Keeping ``|sin(θ2 − θ1)| ≥ ε``
(a singularity margin) leaves the annulus

    r ∈ [R sin(asin(ε)/2), R cos(asin(ε)/2)],   R = 4L(n + 1).

Adding cells multiplies R by (n + 1) but the inertia coefficients grow as n³.

Units: m, rad, kg, kg·m².
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sepa.robots import RIG_HALF_LENGTH_M, RIG_LINK_MASS_KG, multicell, multicell_coefficients


class WorkspaceStudyParams(BaseModel):
    """A multi-cell robot whose workspace to report (defaults: the rig's link dimensions)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cells: int = Field(ge=1, le=50, description="number of cells (junctions n = cells − 1)")
    half_length_m: float = Field(
        RIG_HALF_LENGTH_M, gt=0, allow_inf_nan=False, description="link half-length L, m (links are 2L long)"
    )
    mass_kg: float = Field(
        RIG_LINK_MASS_KG,
        gt=0,
        allow_inf_nan=False,
        description="normal link mass m, kg (only for the inertia entries in kg·m²)",
    )
    singularity_margin: float = Field(
        0.0, ge=0, lt=1, allow_inf_nan=False, description="smallest allowed |sin(θ2 − θ1)| (0: the whole open disc)"
    )


def reach_radius_m(cells: int, half_length_m: float, theta1_rad, theta2_rad):
    """Tip distance from the base, 4L(n + 1)|cos((θ2 − θ1)/2)|, m (scalars or arrays)."""
    return 4.0 * half_length_m * cells * np.abs(np.cos((np.asarray(theta2_rad) - np.asarray(theta1_rad)) / 2.0))


def max_reach_m(cells: int, half_length_m: float) -> float:
    """Radius of the workspace disc, 4L(n + 1), m."""
    return 4.0 * half_length_m * cells


def reachable_radii_m(cells: int, half_length_m: float, singularity_margin: float = 0.0) -> tuple[float, float]:
    """(inner, outer) radius of the region with |sin(θ2 − θ1)| ≥ margin on the branch 0 < θ2 − θ1 < π, m.

    With margin 0 this is (0, R): the open disc (both bounds are singular and not reached).
    """
    r = max_reach_m(cells, half_length_m)
    half = math.asin(singularity_margin) / 2.0  # δ ∈ [asin ε, π − asin ε]
    return r * math.sin(half), r * math.cos(half)


@dataclass(frozen=True)
class GrowthRow:
    """Reach and inertia of a robot of ``cells`` cells (inertia entries 2ξJ and ψJ in kg·m²)."""

    cells: int
    max_reach_m: float
    reach_ratio: float
    xi: int
    psi: int
    m11_kgm2: float
    m12_kgm2: float
    inertia_ratio: float


@dataclass(frozen=True)
class WorkspaceResult:
    params: WorkspaceStudyParams
    max_reach_m: float
    inner_radius_m: float
    outer_radius_m: float
    growth: tuple[GrowthRow, ...]

    @property
    def shape(self) -> str:
        """'disc' (no margin) or 'annulus' (a singularity margin cuts out the centre)."""
        return "disc" if self.params.singularity_margin == 0.0 else "annulus"

    def to_json_dict(self) -> dict:
        p = self.params
        return {
            "cells": p.cells,
            "half_length_m": p.half_length_m,
            "max_reach_m": round(self.max_reach_m, 9),
            "singularity_margin": p.singularity_margin,
            "region": {
                "shape": self.shape,
                "inner_radius_m": round(self.inner_radius_m, 9),
                "outer_radius_m": round(self.outer_radius_m, 9),
                "branch": "0 < theta2 - theta1 < pi",
            },
            "growth": [
                {
                    "cells": g.cells,
                    "max_reach_m": round(g.max_reach_m, 9),
                    "reach_ratio": g.reach_ratio,
                    "xi": g.xi,
                    "psi": g.psi,
                    "m11_kgm2": round(g.m11_kgm2, 12),
                    "m12_kgm2": round(g.m12_kgm2, 12),
                    "inertia_ratio": round(g.inertia_ratio, 9),
                }
                for g in self.growth
            ],
        }


def run_workspace_study(params: WorkspaceStudyParams) -> WorkspaceResult:
    """Region of the requested robot and reach/inertia for every cell count from 1 to ``cells``."""
    rows = []
    one_cell_m11 = multicell(cells=1, mass_kg=params.mass_kg, half_length_m=params.half_length_m).a11
    for k in range(1, params.cells + 1):
        xi, psi = multicell_coefficients(k - 1)
        model = multicell(cells=k, mass_kg=params.mass_kg, half_length_m=params.half_length_m)
        reach = max_reach_m(k, params.half_length_m)
        rows.append(GrowthRow(k, reach, float(k), int(xi), int(psi), model.a11, model.a12, model.a11 / one_cell_m11))
    inner, outer = reachable_radii_m(params.cells, params.half_length_m, params.singularity_margin)
    return WorkspaceResult(params, max_reach_m(params.cells, params.half_length_m), inner, outer, tuple(rows))


def format_workspace_report(r: WorkspaceResult) -> str:
    p = r.params
    if r.shape == "disc":
        region = (
            f"open disc of radius {r.outer_radius_m:.4f} m (rim: fully extended singularity, "
            f"centre: folded singularity)"
        )
    else:
        region = (
            f"annulus {r.inner_radius_m:.4f} m to {r.outer_radius_m:.4f} m "
            f"(|sin(theta2 - theta1)| >= {p.singularity_margin:g})"
        )
    lines = [
        f"Workspace of the {p.cells}-cell robot, L = {p.half_length_m:.6g} m, branch 0 < theta2 - theta1 < pi",
        f"max reach 4L(n+1) = {r.max_reach_m:.4f} m; reachable region: {region}",
        f"{'cells':>5} {'reach m':>8} {'x reach':>8} {'2xi':>6} {'psi':>6} {'M11 kg·m²':>11} {'x inertia':>10}",
    ]
    for g in r.growth:
        lines.append(
            f"{g.cells:>5} {g.max_reach_m:>8.4f} {g.reach_ratio:>8.1f} {2 * g.xi:>6} {g.psi:>6} "
            f"{g.m11_kgm2:>11.5g} {g.inertia_ratio:>10.2f}"
        )
    return "\n".join(lines)


def _linkage_points(cells: int, half_length_m: float, theta1: float, theta2: float) -> list[np.ndarray]:
    """Closed outlines (diamonds) of every cell at one configuration: each link drawn once, m."""
    u1 = 2.0 * half_length_m * np.array([math.cos(theta1), math.sin(theta1)])
    u2 = 2.0 * half_length_m * np.array([math.cos(theta2), math.sin(theta2)])
    out = []
    for k in range(cells):
        base = k * (u1 + u2)  # junction k (k = 0 is the base)
        out.append(np.array([base, base + u1, base + u1 + u2, base + u2, base]))
    return out


def plot_workspace(result: WorkspaceResult, path: str | Path, max_rings: int = 6) -> Path:
    """Write a PNG of the reachable region on the rig's branch for several cell counts, with a sketch
    of the requested robot at θ2 − θ1 = π/2 pointing up."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Wedge

    p = result.params
    counts = sorted({int(round(x)) for x in np.linspace(1, p.cells, min(p.cells, max_rings))})
    fig = Figure(figsize=(7, 7))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    colours = matplotlib.colormaps["viridis"](np.linspace(0.15, 0.85, len(counts)))
    for colour, k in zip(reversed(colours), reversed(counts)):
        inner, outer = reachable_radii_m(k, p.half_length_m, p.singularity_margin)
        ax.add_patch(
            Wedge(
                (0, 0),
                outer,
                0,
                360,
                width=outer - inner,
                facecolor=colour,
                alpha=0.35,
                edgecolor=colour,
                label=f"{k} cell(s): {inner:.3f} m < r < {outer:.3f} m",
            )
        )
    # tip positions of the requested robot sampled over (θ1, δ) inside the margin, as a check of the formula
    lowest = max(math.asin(p.singularity_margin), 1e-3)
    delta = np.linspace(lowest, math.pi - lowest, 40)
    for theta1 in np.linspace(-math.pi, math.pi, 72, endpoint=False):
        r = reach_radius_m(p.cells, p.half_length_m, theta1, theta1 + delta)
        phi = theta1 + delta / 2.0
        ax.plot(r * np.cos(phi), r * np.sin(phi), ".", ms=1, color="0.4")
    for outline in _linkage_points(p.cells, p.half_length_m, math.pi / 4, 3 * math.pi / 4):
        ax.plot(outline[:, 0], outline[:, 1], "-o", color="tab:red", lw=1.5, ms=3)
    lim = 1.08 * result.max_reach_m
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    ax.set_title(f"reachable region, branch 0 < θ2 − θ1 < π (margin {p.singularity_margin:g})")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, format="png", dpi=90)
    return out
