"""An excitation flight in process: the control core (built from one airframe file) against the SITL plant
(built from another, the truth), one control period of physics per tick, no sockets.

The measurement of tick k is taken after the plant has flown command k-1 for one period, so the loop's
delay is zero ticks here; ``delay_ticks`` holds each command back that many ticks before the plant sees it
(a known round trip for tests).
"""

from __future__ import annotations

import numpy as np

from vtol_companion.airframe import Airframe
from vtol_companion.identification.data import FlightData
from vtol_companion.identification.excitation import AXES, ExcitationSchedule, design_excitation

HOVER_ALTITUDE_M = 50.0


def simulate_excitation(truth: Airframe, nominal: Airframe, *, duration_s: float = 30.0, rate_hz: float = 250.0,
                        axes: tuple[str, ...] = AXES, seed: int = 0, noise: float = 0.0,
                        gyro_noise_radps: float = 0.0, delay_ticks: int = 0, schedule=None) -> FlightData:
    """Fly ``nominal``'s controller on the ``truth`` plant with the excitation; the data identification reads."""
    from sitl_plant.ckernel import shared_kernel  # the plant's RK4 compiled where it builds: the same floats
    from sitl_plant.dynamics import Plant, PlantConfig
    from vtol_companion.control.config import layered_controller_config
    from vtol_companion.control.factory import build_controllers
    from vtol_companion.runtime.core import ControlCore
    from vtol_companion.telemetry import Attitude, LocalPosition

    if schedule is None:
        schedule = ExcitationSchedule(design_excitation(nominal, rate_hz, axes, duration_s=duration_s, seed=seed))
    # the controller a run on ``nominal`` flies: its airframe file's [controller] tuning over the defaults
    tuning = layered_controller_config(nominal.controller_tuning, nominal.path or nominal.name, None)
    core = ControlCore(nominal, rate_hz, build_controllers(nominal, rate_hz, tuning), schedule)
    plant = Plant(
        truth, PlantConfig(process_noise_std=noise, gyro_noise_std_radps=gyro_noise_radps, seed=seed), shared_kernel
    )
    plant.reset_hover(HOVER_ALTITUDE_M)
    dt_ns = round(1e9 / rate_hz)
    n = round(duration_s * rate_hz)
    hover = list(plant.hover_command())
    queue = [hover] * delay_ticks
    cmd_t, cmds, att_t, rates, angles, pos_t, vz = [], [], [], [], [], [], []
    for k in range(n):
        m = plant.measure()
        t_ns = k * dt_ns
        att = Attitude(t_ns, m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps)
        frames: list = [att]
        att_t.append(t_ns / 1e9)
        rates.append((m.p_radps, m.q_radps, m.r_radps))
        angles.append((m.roll_rad, m.pitch_rad, m.yaw_rad))
        if k % 5 == 0:  # LOCAL_POSITION_NED at 50 Hz
            pn, vn = m.position_ned_m, m.velocity_ned_mps
            frames.append(LocalPosition(t_ns, pn[0], pn[1], pn[2], vn[0], vn[1], vn[2]))
            pos_t.append(t_ns / 1e9)
            vz.append(vn[2])
        out = core.tick(t_ns, frames)
        c = [float(x) for x in out.motor_cmd_norm]
        cmd_t.append(t_ns / 1e9)
        cmds.append(c)
        queue.append(c)
        plant.advance(queue.pop(0), dt_ns)
    return FlightData(
        source=f"in-process simulation of {truth.name} (seed {seed})",
        airframe=nominal,
        rate_hz=rate_hz,
        cmd_t_s=np.asarray(cmd_t),
        cmd_norm=np.asarray(cmds),
        att_t_s=np.asarray(att_t),
        rates_radps=np.asarray(rates),
        angles_rad=np.asarray(angles),
        pos_t_s=np.asarray(pos_t),
        vz_mps=np.asarray(vz),
    )
