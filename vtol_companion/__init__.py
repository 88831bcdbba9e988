"""vtol-companion: MPC/LQR attitude-rate control for multirotors over MAVLink, with MCAP recording."""

__version__ = "0.1.0"
