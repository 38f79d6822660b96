"""pyserial's name for the ``visca-udp://`` handler (``protocol_<scheme>``); the code is :mod:`drivers.visca.udp`."""

from drivers.visca.udp import Serial  # noqa: F401
