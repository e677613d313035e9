"""Layer 1, Lie groups: SO(3) (:mod:`jaxvs.lie.so3`) and SE(3) (:mod:`jaxvs.lie.se3`)."""
