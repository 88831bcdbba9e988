"""Names and orderings shared by the symbolic model, the generated code and its users (no sympy here)."""

from __future__ import annotations

POSITION_STATES = ("x", "y", "z")
ANGLE_STATES = ("psi", "theta", "phi")
VELOCITY_STATES = ("x_dot", "y_dot", "z_dot")
ANGLE_RATE_STATES = ("psi_dot", "theta_dot", "phi_dot")
OUTPUTS = ("roll_rate", "pitch_rate", "yaw_rate", "thrust")


def state_names(n_rotors: int, rotor_lag: bool) -> tuple[str, ...]:
    """State names in the paper's order, rotor speeds appended when the lag is modelled."""
    base = POSITION_STATES + ANGLE_STATES + VELOCITY_STATES + ANGLE_RATE_STATES
    return base + (tuple(f"omega{i + 1}" for i in range(n_rotors)) if rotor_lag else ())


def input_names(n_rotors: int) -> tuple[str, ...]:
    return tuple(f"omega{i + 1}_sq" for i in range(n_rotors))


def param_names(n_rotors: int, full_inertia: bool) -> tuple[str, ...]:
    """Order of the numeric parameter vector fed to the generated functions (see numeric.param_vector)."""
    inertia = ("I_xx", "I_yy", "I_zz") + (("I_xy", "I_xz", "I_yz") if full_inertia else ())
    rotors = tuple(n for i in range(1, n_rotors + 1) for n in (f"r_x{i}", f"r_y{i}", f"r_z{i}", f"s{i}"))
    return ("m", "g", *inertia, "k_T", "k_Q", "k_H", "I_r", "tau", "c_d", "c_w", *rotors)
