"""Hardware link: everything between the flight computer and the ESC/servo boards.

What lives here: the wire protocols (MAVLink 2 with the HALO dialect, and a COBS/CRC serial
framing), the transports (UDP with peer pinning, TCP, serial, pty, in-memory), and the bridge
core (``bridge``: thrust curve, failsafes, the joint-target gate, joint path, grippers, link
supervision; explicit times in, messages and events out).

May import: ``halo_ros.core`` and ``halo_ros.hardware`` (plus pymavlink, pyserial-free termios).
Never rclpy. Transport threads may block on I/O; links, transports and codecs read only injected
clocks (I/O time: monotonic / wall for MAVLink signing); the bridge core never reads a clock.
"""
