"""Vehicle parameters: every controller's gains exposed, named within 16 characters, and
a set changes the gains the controller is built with."""

import pytest

from onboard.control import registry
from onboard.control.gains import gains_of, leaves, with_overrides
from onboard.parameters import VehicleParameters, param_name
from protocol.params import ParamRejected


def test_every_gain_of_every_controller_is_a_parameter():
    vp = VehicleParameters()
    names = vp.store.names()
    assert len(names) == len(set(names)) and all(len(n) <= 16 for n in names)
    for cname in registry.names():
        g = gains_of(registry.create(cname))
        assert type(g) is registry.GAINS[cname]
        exposed = {path for c, path in vp._gain_params.values() if c == cname}
        assert exposed == set(leaves(g)), cname


def test_setting_a_gain_rebuilds_the_controller_with_it():
    vp = VehicleParameters(controller="alqt")
    name = param_name("AQT", "pos.kp_rad_per_m")
    vp.store.set(name, 0.3)
    gains = vp.controller_gains()
    assert gains == {"pos.kp_rad_per_m": pytest.approx(0.3)}
    c = registry.create("alqt", gains=gains)
    assert c.g.pos.kp_rad_per_m == pytest.approx(0.3)
    assert vp.controller_gains("baseline") == {}


def test_overrides_reject_unknown_paths_and_bad_values():
    g = gains_of(registry.create("ppb_indirect"))
    assert with_overrides(g, {"ppb_lateral.rho_inf_m": 0.5}).ppb_lateral.rho_inf_m == 0.5
    with pytest.raises(ValueError, match="nope"):
        with_overrides(g, {"pos.nope": 1.0})
    with pytest.raises(ValueError, match="finite"):
        with_overrides(g, {"pos.k1": float("nan")})


def test_controller_and_filter_cannot_change_in_flight():
    class FakeCommander:
        armed = True

    class Proc:
        class pipeline:
            commander = FakeCommander()

    vp = VehicleParameters()
    vp.attach(Proc())
    with pytest.raises(ParamRejected, match="disarmed"):
        vp.store.set("CTRL_TYPE", 2)
    assert vp.store["CTRL_TYPE"] == 1
