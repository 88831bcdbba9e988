"""sitl_plant: an independent numeric F450 simulator with the MAVLink face of an autopilot.

It shares only the airframe file format and loader with vtol_companion, never the equations: the plant
is a check of the controller's model, not a copy of it.
"""
