"""The classical log-barrier Lyapunov backstepping law (Tee, Ge, Tay 2009)."""
