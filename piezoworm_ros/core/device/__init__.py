"""The I/O device's framed protocol and the host's link to it."""
