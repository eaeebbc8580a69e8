"""The autopilot side of the link: parameters, origin, time sync, health (all sans-IO)."""
