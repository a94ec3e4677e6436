"""Fleets of vehicles: certificates, the MAVLink stand-in vehicle, the onboard wheel check."""
