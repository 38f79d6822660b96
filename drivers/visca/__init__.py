"""The VISCA driver: :mod:`.codec` (pure), :mod:`.unit` (``ViscaUnit``), :mod:`.udp` (``visca-udp://``)."""

import serial

# pyserial looks up "<package>.protocol_<scheme>": visca-udp:// lives here
if "drivers.visca" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("drivers.visca")
