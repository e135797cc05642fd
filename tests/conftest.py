"""Shared test settings: hypothesis profiles sized for a 2-core CI machine; fixtures several
modules use (helpers/ holds the shared helper functions)."""

import signal
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ci")


@pytest.fixture
def close_virtual_buses() -> Iterator[None]:
    """Shut down, after the test, every bus helpers.bus.virtual_bus opened."""
    yield
    from helpers.bus import close_buses

    close_buses()


@pytest.fixture
def keep_signals() -> Iterator[None]:
    """The CLIs' mains install SIGINT/SIGTERM handlers; give pytest its own back."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in old.items():
        signal.signal(s, h)
