"""Layer 5, episodes and worlds: trial sampling, scenes, worlds (free camera, Panda), the
servo loop and how an episode is scored."""
