"""Ports to the outside: the vehicle and sensor ports, MAVLink, the systemd service."""
