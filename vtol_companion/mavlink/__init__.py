"""The MAVLink boundary of vtol_companion, one concept per module; the only package importing pymavlink.

* ``codec``: frames <-> :mod:`vtol_companion.telemetry` values (one decoder, one encoder; the only
  pymavlink import),
* ``links``: connection strings and the non-blocking UDP / TCP / serial byte pipes,
* ``profiles``: the three output profiles and the px4 output-follow check,
* ``adapter``: the stateful :class:`~vtol_companion.mavlink.adapter.MavlinkAdapter` on top of them.

Inward, the runtime sees only the telemetry types; outward it hands normalised motor commands c in [0, 1].
Log replay uses the codec without any link.
"""
