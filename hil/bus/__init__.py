"""The CAN bus layer: connection strings, the relay, and hilgate's loopback bus."""

from hil.bus.connection import BusSpec, open_bus, parse_connection

__all__ = ["BusSpec", "open_bus", "parse_connection"]
