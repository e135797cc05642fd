"""Opening a python-can bus from configuration, the same way on every interface.

Owns :class:`BusConfig` (interface, channel, bitrate: python-can's own names, as in
``python -m can.logger -i/-c/-b``), its argparse options, and :func:`open_bus`. Three
interfaces are used by this project: ``socketcan`` (vcan0/can0 on the gateway), ``virtual``
(in one process) and ``udp_multicast`` (separate processes on a machine without kernel CAN).
udp_multicast is refused outside a private network namespace holding nothing but loopback
(``unshare -rn``, see docs/design.md): its datagrams would otherwise leave the machine.
"""

from __future__ import annotations

import argparse
import socket
from dataclasses import dataclass
from typing import Any

import can

__all__ = ["BusConfig", "BusError", "open_bus", "add_bus_arguments", "bus_config_from_args",
           "in_private_netns", "UDP_MULTICAST_GROUP"]

INTERFACES = ("socketcan", "virtual", "udp_multicast")
UDP_MULTICAST_GROUP = "239.74.163.2"  # IPv4 group: docs/design.md routes 224.0.0.0/4 via lo
DEFAULT_CHANNEL = {"socketcan": "vcan0", "virtual": "gimbal", "udp_multicast": UDP_MULTICAST_GROUP}


class BusError(ValueError):
    """A bus cannot be opened as configured; the message says why."""


@dataclass(frozen=True)
class BusConfig:
    interface: str = "virtual"
    channel: str | None = None  # None: the interface's default above
    bitrate: int = 1_000_000

    def __post_init__(self) -> None:
        if self.interface not in INTERFACES:
            raise BusError(f"bus interface {self.interface!r} is not one of "
                           f"{', '.join(INTERFACES)}")
        if not isinstance(self.bitrate, int) or not 10_000 <= self.bitrate <= 1_000_000:
            raise BusError(f"bitrate must be an integer in 10000..1000000 bit/s, "
                           f"got {self.bitrate!r}")
        if self.channel is not None and not (isinstance(self.channel, str) and self.channel):
            raise BusError(f"bus channel must be a non-empty string, got {self.channel!r}")

    @property
    def resolved_channel(self) -> str:
        return self.channel if self.channel is not None else DEFAULT_CHANNEL[self.interface]


def in_private_netns() -> bool:
    """True if this process's network namespace has no interface but loopback."""
    try:
        names = [name for _i, name in socket.if_nameindex()]
    except OSError:
        return False
    return names == ["lo"]


def open_bus(config: BusConfig, **extra: Any) -> can.BusABC:
    """A python-can bus for ``config``; BusError naming the interface when it cannot open."""
    kwargs: dict[str, Any] = {"interface": config.interface, "channel": config.resolved_channel}
    if config.interface == "udp_multicast":
        if not in_private_netns():
            raise BusError(
                "udp_multicast is only allowed inside a private network namespace holding only "
                "loopback (run under: unshare -rn sh -c 'ip link set lo up; ip link set lo "
                "multicast on; ip route add 224.0.0.0/4 dev lo; ...')")
        kwargs["fd"] = False
    elif config.interface == "socketcan":
        pass  # bitrate is a property of the kernel interface (ip link), not of the socket
    else:
        kwargs["bitrate"] = config.bitrate
    kwargs.update(extra)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ImportError, ValueError) as exc:
        raise BusError(f"cannot open {config.interface} bus {config.resolved_channel!r}: {exc}"
                       ) from None


def add_bus_arguments(parser: argparse.ArgumentParser, default_interface: str = "virtual") -> None:
    """python-can's -i/-c/-b options."""
    parser.add_argument("-i", "--interface", default=default_interface, choices=INTERFACES,
                        help=f"python-can interface (default {default_interface})")
    parser.add_argument("-c", "--channel", default=None,
                        help="channel: vcan0 (socketcan), any name (virtual), a multicast group "
                             f"(udp_multicast, default {UDP_MULTICAST_GROUP})")
    parser.add_argument("-b", "--bitrate", type=int, default=1_000_000,
                        help="bit rate in bit/s (default 1000000; bus-load arithmetic uses it)")


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    return BusConfig(interface=args.interface, channel=args.channel, bitrate=args.bitrate)
