"""Gains file: shipped file = fresh synthesis, round trip, refusal of other parameters and of
malformed files, the link-2 scheduling function (Eq 3.23-3.24, Appendix B.2), spec validation."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.model import control_model, default_params
from gimbal_rt.synthesis.design import synthesize
from gimbal_rt.synthesis.gains import (
    Gains,
    GainsError,
    default_gains,
    load_gains,
    save_gains,
)
from gimbal_rt.synthesis.spec import SpecError, default_spec, load_spec, spec_from_dict

CM = control_model()
SHIPPED = Path(str(resources.files("gimbal_rt.data").joinpath("gains.toml")))


@pytest.fixture(scope="module")
def fresh() -> Gains:
    return synthesize()


def _all_gains(g: Gains) -> list[np.ndarray]:
    c, o = g.controller, g.observer
    out = [c.k1, c.neg.k_min, c.neg.k_max, c.pos.k_min, c.pos.k_max, c.k3]
    for link in (o.link1, o.link2, o.link3, o.link2_polytope):
        assert link is not None
        out += [link.l_full, link.l_position]
    return out


def test_shipped_file_equals_a_fresh_synthesis(fresh: Gains) -> None:
    shipped = load_gains(SHIPPED, default_params())
    assert shipped.params_hash == default_params().hash == fresh.params_hash
    assert shipped.spec == fresh.spec == default_spec()
    for a, b in zip(_all_gains(shipped), _all_gains(fresh), strict=True):
        # Solver round-off only: entries that are zero in exact arithmetic sit near 1e-5.
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3 * max(1.0, float(np.abs(b).max())))
    assert [(r.design, r.link, r.vertex) for r in shipped.regions] == \
        [(r.design, r.link, r.vertex) for r in fresh.regions]
    for r, s in zip(shipped.regions, fresh.regions, strict=True):
        assert r.slowest == pytest.approx(s.slowest, rel=1e-3)


def test_default_gains_uses_the_shipped_file_for_the_shipped_params() -> None:
    g = default_gains(default_params())
    assert g.params_hash == default_params().hash
    assert g.controller.k2(0.5).shape == (3,)  # theta2 bound from the model


def test_round_trip_is_exact(fresh: Gains, tmp_path: Path) -> None:
    path = tmp_path / "g.toml"
    save_gains(fresh, path)
    back = load_gains(path, default_params())
    for a, b in zip(_all_gains(back), _all_gains(fresh), strict=True):
        assert np.array_equal(a, b)
    assert back.spec == fresh.spec and back.params_hash == fresh.params_hash
    assert len(back.regions) == len(fresh.regions)
    for x, y in zip(back.regions, fresh.regions, strict=True):
        assert (math.isnan(x.theta) and math.isnan(y.theta)) or x.theta == y.theta
        assert dataclasses.replace(x, theta=0.0) == dataclasses.replace(y, theta=0.0)
    assert back.observer.link2.gravity_input is True


def test_refuses_gains_of_other_parameters(tmp_path: Path) -> None:
    p = default_params()
    other = dataclasses.replace(p, viscous=2.0)
    with pytest.raises(GainsError, match="params_hash") as err:
        load_gains(SHIPPED, other)
    assert other.hash in str(err.value) and "gimbal-rt synth" in str(err.value)


def _write_modified(tmp_path: Path, edit: object) -> Path:
    data = tomllib.loads(SHIPPED.read_text())
    edit(data)  # type: ignore[operator]
    path = tmp_path / "bad.toml"
    path.write_text(_to_toml(data))
    return path


def _to_toml(data: dict) -> str:
    """Re-emit a parsed gains document as TOML with the project's own writer."""
    from gimbal_rt.synthesis.gains import _emit

    lines: list[str] = []
    _emit(data, "", lines)
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(("edit", "key"), [
    (lambda d: d["controller"].pop("k1"), "controller.k1"),
    (lambda d: d["controller"].__setitem__("k3", [1.0, 2.0]), "controller.k3"),
    (lambda d: d["controller"]["link2"]["neg"].pop("theta_max"), "controller.link2.neg.theta_max"),
    (lambda d: d["observer"]["link2"].__setitem__("model", "magic"), "observer.link2.model"),
    (lambda d: d["observer"]["link1"].__setitem__("l_full", [1.0, 2.0]), "observer.link1.l_full"),
    (lambda d: d["spec"]["controller"]["link1"].__setitem__("settling_time", -1.0),
     "controller.link1.settling_time"),
    (lambda d: d.__setitem__("format", 99), "format"),
    (lambda d: d.pop("control_model"), "control_model: missing"),
    # Same parameters, but the control model's code now computes other numbers: refused too.
    (lambda d: d["control_model"].__setitem__("b2", 50.0), "control_model.b2 = 50.0"),
    (lambda d: d["control_model"].__setitem__("theta1_min", d["control_model"]["theta1_min"]
                                              * (1 + 1e-6)), "control_model.theta1_min"),
])
def test_malformed_file_names_the_key(tmp_path: Path, edit: object, key: str) -> None:
    path = _write_modified(tmp_path, edit)
    with pytest.raises(GainsError, match=key.replace(".", r"\.")):
        load_gains(path, default_params())


def test_model_numbers_within_the_search_precision_load(tmp_path: Path) -> None:
    # the bounds' local search stops within ~1e-9 (relative) of its optimum: such a difference
    # is not a changed model
    want = tomllib.loads(SHIPPED.read_text())["control_model"]["theta1_min"] * (1 + 1e-8)
    g = load_gains(_write_modified(tmp_path, lambda d: d["control_model"].__setitem__(
        "theta1_min", want)), default_params())
    assert dict(g.model)["theta1_min"] == pytest.approx(want, rel=1e-15)


def test_unreadable_or_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(GainsError, match="cannot read"):
        load_gains(tmp_path / "missing.toml", default_params())
    bad = tmp_path / "bad.toml"
    bad.write_text("k1 = [1, 2\n")
    with pytest.raises(GainsError, match="not valid TOML"):
        load_gains(bad, default_params())


def test_scheduling_function(fresh: Gains) -> None:
    c = fresh.controller
    # q2 = +-0.1 are the vertices theta2_pos min / theta2_neg max (Table 3.2).
    np.testing.assert_allclose(c.k2(0.1), c.pos.k_min, atol=1e-9)
    np.testing.assert_allclose(c.k2(-0.1), c.neg.k_max, atol=1e-9)
    # Inside the clamp band |q2| < 0.1 the gain is the clamped one; q2 = 0 counts as positive.
    np.testing.assert_array_equal(c.k2(0.0), c.k2(0.1))
    np.testing.assert_array_equal(c.k2(0.03), c.k2(0.1))
    np.testing.assert_array_equal(c.k2(-0.03), c.k2(-0.1))
    # In between: the linear interpolation of Eq 3.24 with h of Eq 3.23.
    q2 = 1.3
    th = CM.theta2(q2)
    h = (th - c.pos.theta_min) / (c.pos.theta_max - c.pos.theta_min)
    assert c.schedule(q2) == (1, pytest.approx(h))
    np.testing.assert_allclose(c.k2(q2), (1 - h) * c.pos.k_min + h * c.pos.k_max, rtol=1e-12)
    assert c.schedule(-2.0)[0] == -1
    # Beyond the designed range h is clamped, never extrapolated.
    for q in (-7.0, 7.0, -100.0):
        assert 0.0 <= c.schedule(q)[1] <= 1.0


def test_k2_into_writes_in_place(fresh: Gains) -> None:
    c = fresh.controller
    out = np.zeros(3)
    for q2 in np.linspace(-3.2, 3.2, 77):
        res = c.k2_into(float(q2), out)
        assert res is out
        assert tuple(out) == c.k2_floats(float(q2))
        np.testing.assert_array_equal(out, c.k2(float(q2)))
    assert all(isinstance(x, float) for x in c.k2_floats(0.7))


def test_gain_arrays_are_read_only(fresh: Gains) -> None:
    with pytest.raises(ValueError):
        fresh.controller.k1[0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        fresh.controller.k1 = np.zeros(3)  # type: ignore[misc]


def test_spec_validation(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match=r"controller: unknown key\(s\) link4"):
        spec_from_dict({"controller": {"link4": {}}})
    with pytest.raises(SpecError, match="controller.link2.cone_deg"):
        spec_from_dict({"controller": {"link2": {"cone_deg": 95.0}}})
    with pytest.raises(SpecError, match="observer_full.link1.settling_time"):
        spec_from_dict({"observer_full": {"link1": {"settling_time": "fast"}}})
    with pytest.raises(SpecError, match="delay_cycles"):
        spec_from_dict({"delay_cycles": 1.5})
    with pytest.raises(SpecError, match="unknown key"):
        spec_from_dict({"controler": {}})
    path = tmp_path / "spec.toml"
    path.write_text("[controller.link2]\nsettling_time = 1.0\n")
    s = load_spec(path)
    assert s.controller[1].settling_time == 1.0 and s.controller[1].cone_deg == 5.0
    assert s.controller[0] == default_spec().controller[0]
