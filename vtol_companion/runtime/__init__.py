"""The companion runtime: a pure control core, a fixed-rate loop around it, and the run configuration.

* :mod:`~vtol_companion.runtime.reference` parses reference schedules (``roll_rate=0.5@1.0,...``).
* :mod:`~vtol_companion.runtime.core` is the pure per-tick logic (state, reference, altitude hold,
  supervisor, stale-telemetry failsafe): no socket, no clock, so log replay drives it with recorded frames.
* :mod:`~vtol_companion.runtime.loop` runs the core on absolute monotonic deadlines against a MAVLink
  adapter and records everything.
* :mod:`~vtol_companion.runtime.config` is the validated TOML run configuration.
"""
