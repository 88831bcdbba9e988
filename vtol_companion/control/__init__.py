"""Rate controllers (LQR, constrained MPC) and the supervisor that picks between them. Pure code."""
