"""Static balancing of a vertical multi-cell robot (docs/domain/studies.md#static-balancing,
docs/domain/robots.md#statically-balanced-vertical-robot).

A counter-cell (the main cell mirrored through the base, links of mass m) carrying one counter
mass ``Mc = 2 m n (n + 2)`` at its far corner cancels gravity in every configuration of an
n-junction robot. The price is inertia: the balanced robot obeys the horizontal equations with
``ξ̃ = 8n³ + 36n² + 50n + 20`` and ``ψ̃ = 16n³ + 72n² + 92n + 24`` in place of ξ, ψ.

Units: kg, m, kg·m², N·m.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from sepa.robots import RIG_HALF_LENGTH_M, RIG_LINK_MASS_KG, balancing_mass_kg, multicell, multicell_coefficients


class BalanceStudyParams(BaseModel):
    """A vertical multi-cell robot to balance (defaults: the rig's link mass and half-length)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cells: int = Field(ge=1, le=50, description="number of cells (junctions n = cells − 1)")
    mass_kg: float = Field(RIG_LINK_MASS_KG, gt=0, allow_inf_nan=False, description="normal link mass m, kg")
    half_length_m: float = Field(
        RIG_HALF_LENGTH_M, gt=0, allow_inf_nan=False, description="link half-length L, m (links are 2L long)"
    )


@dataclass(frozen=True)
class BalanceResult:
    """Counter mass and the inertia coefficients with and without balancing.

    ``m11`` is the diagonal inertia entry 2ξJ and ``m12`` the coupling amplitude ψJ (kg·m²),
    ``gravity_nm`` the unbalanced gravity coefficient m g L φg (N·m; zero once balanced).
    """

    cells: int
    junctions: int
    counter_mass_kg: float
    xi: int
    psi: int
    xi_balanced: int
    psi_balanced: int
    j_kgm2: float
    m11_kgm2: float
    m12_kgm2: float
    m11_balanced_kgm2: float
    m12_balanced_kgm2: float
    gravity_nm: float
    gravity_balanced_nm: float

    def to_json_dict(self) -> dict:
        """``{"counter_mass_kg": Mc, "xi": ξ̃, "psi": ψ̃}`` (the balanced robot's coefficients)."""
        return {"counter_mass_kg": round(self.counter_mass_kg, 6), "xi": self.xi_balanced, "psi": self.psi_balanced}


def run_balance_study(params: BalanceStudyParams) -> BalanceResult:
    """Counter mass and inertia growth of balancing, built from sepa.robots' multi-cell models."""
    n = params.cells - 1
    xi, psi = multicell_coefficients(n, balanced=False)
    xi_b, psi_b = multicell_coefficients(n, balanced=True)
    common = dict(
        cells=params.cells, mass_kg=params.mass_kg, half_length_m=params.half_length_m, orientation="vertical"
    )
    plain = multicell(balanced=False, **common)
    balanced = multicell(balanced=True, **common)
    return BalanceResult(
        cells=params.cells,
        junctions=n,
        counter_mass_kg=balancing_mass_kg(n, params.mass_kg),
        xi=int(xi),
        psi=int(psi),
        xi_balanced=int(xi_b),
        psi_balanced=int(psi_b),
        j_kgm2=params.mass_kg * params.half_length_m**2 / 3.0,
        m11_kgm2=plain.a11,
        m12_kgm2=plain.a12,
        m11_balanced_kgm2=balanced.a11,
        m12_balanced_kgm2=balanced.a12,
        gravity_nm=plain.gravity_nm,
        gravity_balanced_nm=balanced.gravity_nm,
    )


def format_balance_report(r: BalanceResult, params: BalanceStudyParams) -> str:
    """Plain-text report."""
    return "\n".join(
        [
            f"Static balancing: {r.cells} cell(s) (n = {r.junctions} junction(s)), m = {params.mass_kg:g} kg, "
            f"L = {params.half_length_m:.6g} m, J = {r.j_kgm2:.6g} kg·m²",
            f"counter mass Mc = 2 m n (n+2) = {r.counter_mass_kg:.6g} kg",
            f"{'':<12} {'xi':>6} {'psi':>6} {'M11 = 2xiJ kg·m²':>18} {'M12 = psiJ kg·m²':>18} {'gravity N·m':>12}",
            f"{'unbalanced':<12} {r.xi:>6} {r.psi:>6} {r.m11_kgm2:>18.6g} {r.m12_kgm2:>18.6g} {r.gravity_nm:>12.6g}",
            f"{'balanced':<12} {r.xi_balanced:>6} {r.psi_balanced:>6} {r.m11_balanced_kgm2:>18.6g} "
            f"{r.m12_balanced_kgm2:>18.6g} {r.gravity_balanced_nm:>12.6g}",
            f"inertia growth from balancing: M11 x{r.m11_balanced_kgm2 / r.m11_kgm2:.3f}, "
            f"M12 x{r.m12_balanced_kgm2 / r.m12_kgm2:.3f}",
        ]
    )
