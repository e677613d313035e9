"""Layer 3, estimation: poses from measurements (the EKF on SE(3), PnP, the edge refinement,
the alpha-beta pose filter)."""
