"""The plant's equations of motion as readable Python: the reference the generated RK4 step is checked against.

``make_derivative`` binds an airframe's constants into f(x, w_sp, ext) -> dx/dt (NED position and velocity,
quaternion [w, x, y, z] body->NED, FRD body rates, rotor speeds); ``reference_rk4_step`` and ``project`` are
one classical RK4 step and the projection back onto the constraint set. Independent of
``vtol_companion.model``: it shares only the airframe file.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_plant.rotation import rotation_body2ned
from vtol_companion.airframe import GRAVITY_MPS2, Airframe

N_RIGID = 13  # position 3, velocity 3, quaternion 4, body rates 3; rotor speeds follow


def make_derivative(af: Airframe, linear_drag: float):
    """Build f(x, w_sp, ext) -> dx/dt with every airframe constant bound as a local (fast lookups).

    ext = (torque_body_Nm[3], force_ned_N[3], wind_ned_mps[3], noise_ang_accel[3], noise_lin_accel[3]),
    flattened to 15 floats.
    """
    m_inv = 1.0 / af.mass_kg
    kT = af.k_thrust_N_per_radps2
    kQ = af.k_torque_Nm_per_radps2
    kH = af.k_hub_N_per_radps_mps
    Ir = af.rotor_inertia_kgm2
    inv_tau = 1.0 / af.rotor_time_constant_s
    cd = float(linear_drag)
    cw = float(af.angular_damping_Nm_per_radps)  # body-rate damper (PX4 SIH's SIH_KDW), 0 for most files
    g = GRAVITY_MPS2
    (I00, I01, I02), (I10, I11, I12), (I20, I21, I22) = (tuple(float(v) for v in row) for row in af.inertia_kgm2)
    J = np.linalg.inv(af.inertia)
    (J00, J01, J02), (J10, J11, J12), (J20, J21, J22) = (tuple(float(v) for v in row) for row in J)
    rotors = tuple(
        (float(r.position_m_frd[0]), float(r.position_m_frd[1]), float(r.position_m_frd[2]), float(r.spin_sign_z_frd))
        for r in af.rotors
    )

    def derivative(x: list[float], w_sp: list[float], ext: tuple[float, ...]) -> list[float]:
        _, _, _, vn, ve, vd, qw, qx, qy, qz, p, q, r = x[:N_RIGID]
        tx, ty, tz, fn, fe, fd, wn, we, wd, np_, nq, nr, nn, ne, nd = ext
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation_body2ned(qw, qx, qy, qz)
        # air-relative velocity in body axes (R_ned2body = R_body2ned^T); only x, y matter for the hub force
        an, ae, ad = vn - wn, ve - we, vd - wd
        ub = r00 * an + r10 * ae + r20 * ad
        vb = r01 * an + r11 * ae + r21 * ad
        Fx = Fy = Fz = 0.0
        Mx, My, Mz = tx, ty, tz
        hz = 0.0  # sum s_i * Omega_i (rotor angular momentum / I_r along body z)
        sdw = 0.0  # sum s_i * dOmega_i/dt
        dW = []
        for (rx, ry, rz, s), Wi, Wsi in zip(rotors, x[N_RIGID:], w_sp, strict=True):
            w2 = Wi * Wi
            fz = -kT * w2  # thrust along -z_b
            kw = -kH * Wi  # hub force: in-plane part of the hub's air velocity (z_b = (0, 0, 1) in body)
            fx = kw * (ub + q * rz - r * ry)
            fy = kw * (vb + r * rx - p * rz)
            Fx += fx
            Fy += fy
            Fz += fz
            Mx += ry * fz - rz * fy
            My += rz * fx - rx * fz
            Mz += rx * fy - ry * fx - s * kQ * w2  # lever arm plus reaction torque
            hz += s * Wi
            d = (Wsi - Wi) * inv_tau
            dW.append(d)
            sdw += s * d
        # I omega_dot = M - omega x (I omega + h_r) - I_r * sum(s dOmega) z_b - c_w omega
        Mx, My, Mz = Mx - cw * p, My - cw * q, Mz - cw * r
        Lx = I00 * p + I01 * q + I02 * r
        Ly = I10 * p + I11 * q + I12 * r
        Lz = I20 * p + I21 * q + I22 * r + Ir * hz
        bx = Mx - (q * Lz - r * Ly)
        by = My - (r * Lx - p * Lz)
        bz = Mz - (p * Ly - q * Lx) - Ir * sdw
        pd = J00 * bx + J01 * by + J02 * bz + np_
        qd = J10 * bx + J11 * by + J12 * bz + nq
        rd = J20 * bx + J21 * by + J22 * bz + nr
        # m dv/dt = R (F_body) + m g z_ned - c_drag (v - wind) + external force
        dvn = (r00 * Fx + r01 * Fy + r02 * Fz + fn - cd * an) * m_inv + nn
        dve = (r10 * Fx + r11 * Fy + r12 * Fz + fe - cd * ae) * m_inv + ne
        dvd = (r20 * Fx + r21 * Fy + r22 * Fz + fd - cd * ad) * m_inv + g + nd
        # q_dot = 1/2 q (x) (0, omega)
        dqw = 0.5 * (-qx * p - qy * q - qz * r)
        dqx = 0.5 * (qw * p + qy * r - qz * q)
        dqy = 0.5 * (qw * q - qx * r + qz * p)
        dqz = 0.5 * (qw * r + qx * q - qy * p)
        return [vn, ve, vd, dvn, dve, dvd, dqw, dqx, dqy, dqz, pd, qd, rd, *dW]

    return derivative


def reference_rk4_step(f, x: list[float], w_sp: list[float], ext: tuple[float, ...], h: float) -> list[float]:
    """One classical RK4 step of the reference derivative ``f`` (the oracle for the generated step)."""
    h2 = 0.5 * h
    k1 = f(x, w_sp, ext)
    k2 = f([a + h2 * b for a, b in zip(x, k1, strict=True)], w_sp, ext)
    k3 = f([a + h2 * b for a, b in zip(x, k2, strict=True)], w_sp, ext)
    k4 = f([a + h * b for a, b in zip(x, k3, strict=True)], w_sp, ext)
    h6 = h / 6.0
    return [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]


def project(x: list[float], omega_max_radps: float) -> list[float]:
    """Back onto the constraint set after a step: unit quaternion, rotor speeds within [0, omega_max]."""
    y = list(x)
    qw, qx, qy, qz = y[6:10]
    inv_n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    y[6:10] = [qw * inv_n, qx * inv_n, qy * inv_n, qz * inv_n]
    y[N_RIGID:] = [min(max(w, 0.0), omega_max_radps) for w in y[N_RIGID:]]
    return y
