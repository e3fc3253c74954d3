"""Wire protocols of the bridge ↔ board link (no rclpy).

- :mod:`~halo_ros.hardware.protocols.messages`: the protocol-independent messages both codecs carry.
- :mod:`~.mavlink`: MAVLink 2 codec (pymavlink, ``halo`` dialect, signing).
- :mod:`~.mavlink_dialect`: ``halo.xml`` → Python through pymavlink's mavgen.
- :mod:`~.serialframe`: the COBS-framed serial protocol (spec in its docstring).
- :mod:`~halo_ros.hardware.protocols.base`: codec interface, counters, sequence tracking.
"""
