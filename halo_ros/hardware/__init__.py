"""Hardware link: everything between the flight computer and the ESC/servo boards.

What lives here: the wire protocols (MAVLink 2 with the HALO dialect, and a COBS/CRC serial
framing), the transports (UDP, TCP, serial, pty, in-memory), and the bridge core (``bridge``:
thrust curve, failsafes, joint path, link supervision; explicit times in, messages out).

May import: ``halo_ros.core`` and ``halo_ros.hardware`` (plus pymavlink, pyserial-free termios).
Never rclpy. Transport threads may block on I/O; protocol and bridge logic never read a clock.
"""
