"""The sensor model shared by the drive emulator and the busless loop (drive_emulator.sensors)."""

from __future__ import annotations

import math

import pytest

from drive_emulator.sensors import GimbalSensors, SensorConfig, SensorFault

QUIET = SensorConfig(position_noise_std=0.0, velocity_noise_std=0.0)


def test_position_is_quantised_to_the_absolute_encoder_counts() -> None:
    s = GimbalSensors(QUIET, seed=0)
    q = [0.123456789, -1.0, 2.5]
    s.sample(q, q, 0)
    res = 2.0 * math.pi / 2**18
    for i in range(3):
        assert s.position_counts[i] == round(q[i] / res)
        assert s.q_meas[i] == s.position_counts[i] * res
        assert abs(s.q_meas[i] - q[i]) <= res / 2 + 1e-15


def test_velocity_is_the_motor_count_difference_over_one_cycle() -> None:
    cfg = QUIET
    assert cfg.motor_counts_per_rev == 2000 * 4 * 50
    s = GimbalSensors(cfg, seed=0)
    v = 0.37  # rad/s
    for k in range(200):
        q = [v * k * cfg.dt] * 3
        s.sample(q, [v] * 3, k)
        if k == 0:
            continue
        # One cycle's count difference is an integer number of counts ...
        counts = s.qd_meas[0] / cfg.velocity_resolution
        assert abs(counts - round(counts)) < 1e-9
    # ... and the velocity over many cycles averages to the true one (counts telescope).
    total = 0.0
    for k in range(200, 1200):
        q = [v * k * cfg.dt] * 3
        s.sample(q, [v] * 3, k)
        total += s.qd_meas[1]
    assert total / 1000 == pytest.approx(v, abs=cfg.velocity_resolution / 1000 + 1e-12)


def test_noise_depends_on_seed_and_cycle_only() -> None:
    cfg = SensorConfig()
    a = GimbalSensors(cfg, seed=7)
    b = GimbalSensors(cfg, seed=7)
    c = GimbalSensors(cfg, seed=8)
    q = [0.2, 0.3, 0.4]
    ra, rb, rc = [], [], []
    for k in range(5000):
        a.sample(q, q, k)
        b.sample(q, q, k)
        c.sample(q, q, k)
        ra.append((*a.q_meas, *a.qd_meas))
        rb.append((*b.q_meas, *b.qd_meas))
        rc.append((*c.q_meas, *c.qd_meas))
    assert ra == rb  # bit for bit
    assert ra != rc
    # A sensor started late sees the same noise at the same cycle (noise is tied to k).
    d = GimbalSensors(cfg, seed=7, q0=q)
    d.sample(q, q, 4999)
    assert d.q_meas == list(ra[4999][:3])


def test_faults_gain_offset_drift_and_window() -> None:
    cfg = QUIET
    faults = [SensorFault(1, "position", start=0.010, end=0.020, gain=0.6),
              SensorFault(2, "velocity", start=0.005, end=math.inf, offset=0.3, drift=2.0),
              SensorFault(3, "position", start=0.0, end=1.0, gain=0.5, offset=0.1)]
    s = GimbalSensors(cfg, seed=0, faults=faults)
    res = cfg.position_resolution
    q = [0.5, 0.0, 0.4]
    for k in range(30):
        s.sample(q, q, k)
        g1 = 0.6 if 10 <= k < 20 else 1.0
        assert s.q_meas[0] == pytest.approx(g1 * 0.5, abs=res)
        assert s.q_clean[0] == pytest.approx(0.5, abs=res)
        assert s.q_meas[2] == pytest.approx(0.5 * 0.4 + 0.1, abs=res)
        off = 0.3 + 2.0 * (k - 5) * cfg.dt if k >= 5 else 0.0
        assert s.qd_meas[1] == pytest.approx(off, abs=1e-12)
        assert s.qd_clean[1] == 0.0
    # Position faults act before quantisation: the drive's counts agree with the reading.
    assert s.q_meas[2] == s.position_counts[2] * res


def test_faults_can_change_while_running() -> None:
    s = GimbalSensors(QUIET, seed=0)
    q = [0.3, 0.3, 0.3]
    s.sample(q, q, 0)
    assert s.q_meas[0] == pytest.approx(0.3, abs=3e-5)
    s.add_fault(SensorFault(1, "position", start=0.0, end=math.inf, offset=0.2))
    s.sample(q, q, 1)
    assert s.q_meas[0] == pytest.approx(0.5, abs=3e-5)
    assert s.active(1)[0] == (1.0, 0.2)
    s.clear_faults()
    s.sample(q, q, 2)
    assert s.q_meas[0] == pytest.approx(0.3, abs=3e-5)


@pytest.mark.parametrize("kwargs, message", [
    (dict(axis=4, sensor="position", start=0.0, end=1.0), "fault.axis"),
    (dict(axis=1, sensor="torque", start=0.0, end=1.0), "fault.sensor"),
    (dict(axis=1, sensor="position", start=2.0, end=1.0), "fault.end"),
    (dict(axis=1, sensor="position", start=0.0, end=1.0, gain=0.0), "fault.gain"),
    (dict(axis=1, sensor="position", start=0.0, end=1.0, offset=math.nan), "fault.offset"),
])
def test_bad_faults_are_refused(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SensorFault(**kwargs)  # type: ignore[arg-type]


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="position_counts_per_rev"):
        SensorConfig(position_counts_per_rev=0)
    with pytest.raises(ValueError, match="velocity_noise_std"):
        SensorConfig(velocity_noise_std=-1.0)
    with pytest.raises(ValueError, match="seed"):
        GimbalSensors(seed=-1)
