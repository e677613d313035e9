"""Layer 7, interfaces: the command line and the robot bridge."""
