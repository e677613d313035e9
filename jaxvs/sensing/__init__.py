"""Layer 2, camera and measurements: the pinhole camera, ray casting, CAD parts, keypoint
measurements and detectors, the edge model and edge images."""
