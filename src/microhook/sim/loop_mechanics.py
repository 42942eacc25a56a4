"""The loop's mechanics: stiffness of the polyimide cantilever and friction on the needle.

The electrode is a polyimide ribbon (Young's modulus ``E``, thickness ``t``, width ``w``)
clamped by its support at ``L`` = ``free_length_um`` from the loop, which sits at the free
end. A force on the loop bends the ribbon as an end-loaded cantilever, ``k = 3 E I / L^3``:

* out of its plane (R's Z), ``I = w t^3 / 12``, so ``k_out = E w t^3 / (4 L^3)``;
* in its plane, across the thread, ``I = t w^3 / 12``, so ``k_in = E t w^3 / (4 L^3)``;
  along the thread the ribbon is loaded axially, ``k_axial = E w t / L``. A push at angle
  ``theta`` to the thread sees the two in series: ``1/k = sin^2/k_in + cos^2/k_axial``.

``k_in / k_out = (w / t)^2``: 100 for the Standard electrode. The ring itself (20 um
wide) is two orders of magnitude stiffer than the ribbon and is taken as rigid.

The needle touches the rim on its surface, whose taper (half-angle ``alpha``, 25 deg on
the demonstration needle's conical point, 0 on the stepped tip's cylinder) tilts the
contact normal. With the rim pushed out by ``u`` (lateral spring force ``k u``) and
carried down by ``w`` (vertical spring force ``k_out w``), Coulomb friction
(``mu = tan(phi)``) holds it on the needle while

    K u tan(alpha - phi) <= w <= K u tan(alpha + phi),   K = k / k_out,

(derivation in ``docs/simulator.md``). A needle moving down carries the rim with it until
``w`` reaches the upper bound, then the rim slides up the needle. So a graze of ``u``
drags the loop down by ``K u tan(alpha + phi)``: with ``K`` near 100 a micrometre of
overlap costs tens of micrometres of drag, which is the paper's failure ("the FME bends
with the needle tip"). A drag beyond ``bend_drag_um`` ends the rollout as ``fme_bent``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microhook.sim.config import FMEConfig

YIELD_STRAIN = 0.03
"""Polyimide's yield strain (Kapton HN datasheet: yield point at 3 % elongation)."""


@dataclass(frozen=True)
class LoopMechanics:
    """Stiffnesses and friction of one electrode, derived from its setup fields."""

    k_out: float
    """Out-of-plane (R's Z) stiffness of the loop on its ribbon, N/m."""
    k_in: float
    """In-plane stiffness across the thread, N/m."""
    k_axial: float
    """In-plane stiffness along the thread (axial), N/m."""
    friction: float
    """Needle-polyimide friction coefficient mu."""
    bend_drag_um: float
    """Drag of the loop beyond which the electrode counts as bent with the needle."""
    lateral_limit_um: float
    """In-plane push at which the ribbon's root reaches the polyimide's yield strain."""

    @classmethod
    def from_config(cls, fme: FMEConfig) -> LoopMechanics:
        e = fme.youngs_modulus_gpa * 1e9  # Pa
        t, w = fme.thickness_um * 1e-6, fme.thread_width_um * 1e-6
        length = fme.free_length_um * 1e-6
        return cls(
            k_out=e * w * t**3 / (4.0 * length**3),
            k_in=e * t * w**3 / (4.0 * length**3),
            k_axial=e * w * t / length,
            friction=fme.friction_coefficient,
            bend_drag_um=fme.bend_drag_um,
            # Root strain of an end-loaded cantilever: 3 w u / (2 L^2).
            lateral_limit_um=2.0
            * YIELD_STRAIN
            * fme.free_length_um**2
            / (3.0 * fme.thread_width_um),
        )

    @property
    def friction_angle(self) -> float:
        """phi = atan(mu), radians."""
        return float(np.arctan(self.friction))

    def lateral_stiffness(self, angle_to_thread: float) -> float:
        """In-plane stiffness (N/m) for a push at ``angle_to_thread`` (rad) to the thread."""
        s2 = float(np.sin(angle_to_thread)) ** 2
        return 1.0 / (s2 / self.k_in + (1.0 - s2) / self.k_axial)

    def stiffness_ratio(self, angle_to_thread: float) -> float:
        """K = k_lateral / k_out: drag per unit of lateral push at the friction limit."""
        return self.lateral_stiffness(angle_to_thread) / self.k_out

    def drag_limits(self, push_um: float, taper_rad: float, ratio: float) -> tuple[float, float]:
        """(least, greatest) drag (um) at which friction holds a rim pushed by ``push_um``
        on a needle surface of half-angle ``taper_rad``."""
        if push_um <= 0.0:
            return 0.0, 0.0
        phi = self.friction_angle
        upper = taper_rad + phi
        high = np.inf if upper >= np.pi / 2 else ratio * push_um * float(np.tan(upper))
        low = max(0.0, ratio * push_um * float(np.tan(taper_rad - phi)))
        return low, high

    def push_at_no_return(self, taper_rad: float, ratio: float) -> float:
        """The push (um) whose greatest drag reaches ``bend_drag_um``."""
        upper = taper_rad + self.friction_angle
        if upper >= np.pi / 2:
            return 0.0
        return self.bend_drag_um / (ratio * float(np.tan(upper)))
