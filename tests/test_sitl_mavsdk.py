"""A real third-party client discovers the SITL as a vehicle: MAVSDK (4.x, in-process C++ library, no
mavsdk_server) connects, sees a PX4 multicopter autopilot and reads attitude and armed state."""

from __future__ import annotations

import asyncio
import math

import pytest

pytestmark = [pytest.mark.realtime, pytest.mark.e2e]

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")


async def _fly(port: int) -> dict:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        out = {
            "autopilot": await system.autopilot_type(),
            "vehicle": await system.vehicle_type(),
            "sysid": await system.get_system_id(),
            "components": await system.component_ids(),
        }
        assert out["autopilot"] == Autopilot.PX4
        assert out["vehicle"] == Vehicle.MULTICOPTER
        telemetry = TelemetryAsync(system)
        samples = []
        async for e in telemetry.subscribe_attitude_euler():
            samples.append(e)
            if len(samples) >= 5:
                break
        out["attitude"] = samples
        async for armed in telemetry.subscribe_armed():
            out["armed"] = armed
            break
        return out


def test_mavsdk_connects_and_reads_attitude(sitl_process):
    with sitl_process(initial="hover") as (port, _):
        out = asyncio.run(asyncio.wait_for(_fly(port), timeout=60))
    assert out["sysid"] == 1
    assert 1 in out["components"]
    assert out["armed"] is False
    stamps = [s.timestamp_us for s in out["attitude"]]
    assert stamps == sorted(stamps) and stamps[-1] > stamps[0]  # a live stream, in order
    for s in out["attitude"]:  # held level on the stand before arming
        assert all(math.isfinite(v) and abs(v) < 1e-6 for v in (s.roll_deg, s.pitch_deg, s.yaw_deg))
