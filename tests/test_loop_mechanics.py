"""The loop's stiffness and friction limits, from the beam and Coulomb formulas."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from microhook.sim.config import FMEConfig, load_setup
from microhook.sim.loop_mechanics import LoopMechanics


def test_standard_electrode_stiffness_by_hand():
    # E w t^3 / (4 L^3) with E = 2.5 GPa, w = 60 um, t = 6 um, L = 650 um.
    mech = LoopMechanics.from_config(FMEConfig())
    assert mech.k_out == pytest.approx(2.5e9 * 60e-6 * 6e-6**3 / (4 * 650e-6**3))
    assert mech.k_out == pytest.approx(0.0295, rel=1e-2)
    assert mech.k_in == pytest.approx(2.95, rel=1e-2)
    assert mech.k_axial == pytest.approx(2.5e9 * 60e-6 * 6e-6 / 650e-6)


@given(
    width=st.floats(10.0, 200.0),
    thickness=st.floats(2.0, 20.0),
    length=st.floats(100.0, 3000.0),
    modulus=st.floats(0.5, 10.0),
)
def test_in_plane_over_out_of_plane_is_width_over_thickness_squared(
    width, thickness, length, modulus
):
    fme = FMEConfig(
        thread_width_um=width,
        thickness_um=thickness,
        free_length_um=length,
        youngs_modulus_gpa=modulus,
    )
    mech = LoopMechanics.from_config(fme)
    assert mech.k_in / mech.k_out == pytest.approx((width / thickness) ** 2, rel=1e-9)
    assert mech.stiffness_ratio(np.pi / 2) == pytest.approx((width / thickness) ** 2, rel=1e-9)


def test_a_push_along_the_thread_meets_the_axial_stiffness():
    mech = LoopMechanics.from_config(FMEConfig())
    assert mech.lateral_stiffness(0.0) == pytest.approx(mech.k_axial)
    assert mech.lateral_stiffness(np.pi / 2) == pytest.approx(mech.k_in)
    assert mech.k_in < mech.lateral_stiffness(np.pi / 4) < mech.k_axial


@given(push=st.floats(0.01, 20.0), taper_deg=st.floats(0.0, 60.0), mu=st.floats(0.0, 1.0))
def test_friction_holds_between_the_wedge_and_the_slide(push, taper_deg, mu):
    mech = dataclasses.replace(LoopMechanics.from_config(FMEConfig()), friction=mu)
    ratio = mech.stiffness_ratio(np.pi / 2)
    low, high = mech.drag_limits(push, np.radians(taper_deg), ratio)
    assert 0.0 <= low <= high
    phi = np.arctan(mu)
    if np.radians(taper_deg) + phi < np.pi / 2:
        assert high == pytest.approx(ratio * push * np.tan(np.radians(taper_deg) + phi))
    # Without friction the rim sits where the taper's normal balances the two springs.
    if mu == 0.0:
        assert low == pytest.approx(high)


def test_on_the_cylinder_the_drag_is_mu_times_the_stiffness_ratio():
    mech = LoopMechanics.from_config(FMEConfig())
    ratio = mech.stiffness_ratio(np.pi / 2)
    low, high = mech.drag_limits(4.0, 0.0, ratio)
    assert low == 0.0
    assert high == pytest.approx(ratio * 0.3 * 4.0)
    assert mech.push_at_no_return(0.0, ratio) == pytest.approx(mech.bend_drag_um / (ratio * 0.3))


def test_no_push_no_drag():
    mech = LoopMechanics.from_config(FMEConfig())
    assert mech.drag_limits(0.0, 0.4, 100.0) == (0.0, 0.0)


def test_the_new_fme_is_stiffer_out_of_plane_and_less_anisotropic():
    standard = LoopMechanics.from_config(load_setup("standard").fme)
    new = LoopMechanics.from_config(load_setup("new_fme").fme)
    assert new.k_out > standard.k_out
    assert new.k_in / new.k_out < standard.k_in / standard.k_out
