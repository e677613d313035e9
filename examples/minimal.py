"""1024 EKF-PBVS episodes of the gear in one jitted call, with the synthetic detector."""

import jax
import jax.numpy as jnp

from jaxvs import cache, camera, detector, evaluation, objects, servo, trials, xla_options

cache.enable()  # keep compiled programs in ~/.cache/jaxvs/xla: a second run does not recompile
part = objects.get("gear")  # a built-in part; objects.load("my_part.stl") for yours
X_o = jnp.asarray(part.keypoints, jnp.float32)  # (9, 3) model keypoints, m
points = jnp.asarray(part.mesh.vertices, jnp.float32)  # (P, 3) the points ADD is scored on
K = camera.intrinsics(615.0, 615.0, 319.5, 239.5)
batch = jax.jit(trials.sample_batch, static_argnums=1)(jax.random.PRNGKey(0), 1024, X_o, K)
noise = detector.SyntheticNoise(sigma_px=1.0)
detect = lambda k, T_co: detector.synthetic(k, T_co, X_o, K, noise)  # noqa: E731
family, preset = evaluation.METHODS["ekf"]  # Table I's EKF-PBVS: 99 % gate, Cauchy-robust start
ekf_pbvs = servo.make_controller(family, X_o, K, dt=1 / 30, **preset)
world = evaluation.make_world("free", 1 / 30)  # the free camera at 0.3 m/s and 1 rad/s per axis
run = jax.jit(
    lambda k, b: servo.run(k, b, world, detect, ekf_pbvs),
    compiler_options=xla_options.compiler_options(),  # 2.4x on the CPU, None on a GPU
)
episodes = run(jax.random.PRNGKey(1), batch)  # 1024 episodes x 300 steps
scores = jax.jit(jax.vmap(lambda e, t: servo.score(e, t, points, part.diameter)))(episodes, batch)
print(f"EKF-PBVS on the gear: {100 * float(scores['success'].mean()):.1f} % of 1024 episodes "
      f"ended within 0.1 diameters (ADD); median final error "
      f"{1000 * float(jnp.median(scores['te'])):.1f} mm")  # fmt: skip
