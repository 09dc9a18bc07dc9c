"""Tests of soibag.control: the controller registry, the seam's lazy imports, helpers."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from soibag.control import (
    CONTROLLER_MEMBERS,
    DEFAULT_U_MAX,
    MPCSolution,
    ShapeController,
    as_command_bound,
    available_controllers,
    check_controller,
    make_controller,
    register_controller,
    target_window,
    unregister_controller,
)


class HoldController:
    """A minimal user controller: always commands zero."""

    follows_path = True

    def __init__(self, n_x: int, *, horizon: int = 2) -> None:
        self.n_x, self.horizon = n_x, horizon

    def reset(self) -> None:
        pass

    def solve(self, x: object, J: object, targets: object) -> MPCSolution:
        z = np.zeros((self.horizon, 12))
        pred = np.broadcast_to(np.asarray(x, dtype=float), (self.horizon, self.n_x, 3)).copy()
        return MPCSolution(z[0], z, pred, 0.0, "hold", 0.0)


def test_builtins_are_registered_and_build() -> None:
    assert {"mpc", "ibvs", "ssvs"} <= set(available_controllers())
    from soibag.mpc import ShapeMPC
    from soibag.servo import IBVSController, SSVSController

    mpc = make_controller("mpc", 8, horizon=4, u_max=0.003)
    assert isinstance(mpc, ShapeMPC) and mpc.horizon == 4
    assert mpc.config.u_max == 0.003
    assert isinstance(make_controller("ibvs", 8, gain=0.2), IBVSController)
    assert isinstance(make_controller("ssvs", 8), SSVSController)
    for name in ("mpc", "ibvs", "ssvs"):
        ctrl = make_controller(name, 8)
        assert isinstance(ctrl, ShapeController)
        check_controller(ctrl)
        # the MPC follows the planned path; the one-step servo laws take static goals
        assert ctrl.follows_path is (name == "mpc")
    assert CONTROLLER_MEMBERS == ("solve", "reset", "horizon", "follows_path")


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown controller 'nope'.*ibvs.*mpc.*ssvs"):
        make_controller("nope", 8)
    with pytest.raises(ValueError, match="unknown controller"):
        unregister_controller("nope")


def test_user_registration_lifecycle() -> None:
    register_controller("test_hold", HoldController)
    try:
        ctrl = make_controller("test_hold", 5, horizon=3)
        assert isinstance(ctrl, HoldController) and ctrl.horizon == 3
        sol = ctrl.solve(np.zeros((5, 3)), np.zeros((15, 12)), np.zeros((3, 5, 3)))
        assert sol.status == "hold"
        with pytest.raises(ValueError, match="already registered"):
            register_controller("test_hold", HoldController)
        register_controller("test_hold", "test_control:HoldController", overwrite=True)
        assert "test_hold" in available_controllers()
    finally:
        unregister_controller("test_hold")
    assert "test_hold" not in available_controllers()


def test_lazy_string_factory_resolves_on_use() -> None:
    register_controller("test_lazy", "soibag.servo:SSVSController")
    try:
        assert type(make_controller("test_lazy", 6)).__name__ == "SSVSController"
    finally:
        unregister_controller("test_lazy")
    register_controller("test_missing", "soibag.servo:NoSuchController")
    try:
        with pytest.raises(AttributeError):
            make_controller("test_missing", 6)
    finally:
        unregister_controller("test_missing")


def test_bad_registrations() -> None:
    with pytest.raises(ValueError, match="non-empty"):
        register_controller("", HoldController)
    with pytest.raises(ValueError, match="module:attribute"):
        register_controller("test_bad", "soibag.servo")
    with pytest.raises(TypeError, match="callable"):
        register_controller("test_bad", 42)  # type: ignore[arg-type]
    register_controller("test_notctrl", lambda n_x: object())
    try:
        with pytest.raises(TypeError, match=r"'test_notctrl'.*missing solve, reset, horizon, "
                                            r"follows_path"):  # fmt: skip
            make_controller("test_notctrl", 6)
    finally:
        unregister_controller("test_notctrl")
    with pytest.raises(ValueError, match="n_x"):
        make_controller("mpc", 2)


def _without(member: str) -> type:
    """HoldController's class without one member of the protocol."""
    members = {k: v for k, v in vars(HoldController).items() if not k.startswith("__")}
    members["__init__"] = HoldController.__init__
    if member == "horizon":  # an instance attribute of HoldController
        members["__init__"] = lambda self, n_x: setattr(self, "n_x", n_x)
    else:
        del members[member]
    return type("Partial", (), members)


@pytest.mark.parametrize("member", ["reset", "follows_path", "solve", "horizon"])
def test_a_factory_returning_a_partial_controller_is_named(member: str) -> None:
    register_controller("test_partial", _without(member))
    try:
        want = "^controller 'test_partial' factory returned: "
        want += rf"controller Partial .*missing {member}$"
        with pytest.raises(TypeError, match=want):
            make_controller("test_partial", 6)
    finally:
        unregister_controller("test_partial")
    with pytest.raises(TypeError, match=f"Partial .*missing {member}$"):
        check_controller(_without(member)(6))


def test_check_controller_types_each_member() -> None:
    check_controller(HoldController(4))
    for member, value, match in (("horizon", 0, "horizon must be an int >= 1"),
                                 ("horizon", 2.0, "horizon must be an int >= 1"),
                                 ("horizon", True, "horizon must be an int >= 1"),
                                 ("follows_path", 1, "follows_path must be a bool"),
                                 ("solve", "fast", "solve must be callable"),
                                 ("reset", None, "reset must be callable")):  # fmt: skip
        ctrl = HoldController(4)
        setattr(ctrl, member, value)
        with pytest.raises(TypeError, match=rf"HoldController: {match}"):
            check_controller(ctrl)
    register_controller("test_badtype", lambda n_x: HoldController(n_x, horizon=0))
    try:
        with pytest.raises(TypeError, match=r"'test_badtype'.*horizon must be an int >= 1"):
            make_controller("test_badtype", 6)
    finally:
        unregister_controller("test_badtype")


def test_control_imports_no_controller() -> None:
    code = (
        "import sys, soibag.control as c; c.available_controllers(); "
        "assert 'soibag.mpc' not in sys.modules and 'soibag.servo' not in sys.modules; "
        "assert 'cvxpy' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_target_window_pads_with_the_goal() -> None:
    path = np.arange(5 * 4 * 3, dtype=float).reshape(5, 4, 3)
    np.testing.assert_array_equal(target_window(path, 0, 3), path[1:4])
    np.testing.assert_array_equal(target_window(path, 3, 3), path[[4, 4, 4]])
    np.testing.assert_array_equal(target_window(path, 4, 2), path[[4, 4]])
    with pytest.raises(ValueError, match="index"):
        target_window(path, 5, 2)
    with pytest.raises(ValueError, match="horizon"):
        target_window(path, 0, 0)
    with pytest.raises(ValueError, match="waypoints"):
        target_window(path[0], 0, 2)


def test_as_command_bound() -> None:
    np.testing.assert_array_equal(as_command_bound(0.01), np.full(12, 0.01))
    np.testing.assert_array_equal(as_command_bound(DEFAULT_U_MAX), np.asarray(DEFAULT_U_MAX))
    with pytest.raises(ValueError, match="u_max"):
        as_command_bound(np.ones(3))
    with pytest.raises(ValueError, match="positive"):
        as_command_bound(-1.0)
    with pytest.raises(ValueError, match="limit"):
        as_command_bound(np.full(12, np.nan), "limit")


def test_solution_repr_is_one_line() -> None:
    sol = HoldController(4).solve(np.zeros((4, 3)), None, None)
    text = repr(sol)
    assert text.startswith("MPCSolution(u=array(12), u_seq=array(2, 12)") and "\n" not in text
