"""The Panda arm worlds: kinematics against MuJoCo's own, IK, twist tracking, limits, episodes.

Every jitted function is compiled once per module (module-scoped fixtures, batched inputs).
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jaxvs.demo_part import demo_keypoints

from jaxvs import camera, detector, panda, se3, servo, so3, trials

CFG = panda.PandaConfig()
K = camera.intrinsics(615.0, 615.0, 320.0, 240.0)
X_O = demo_keypoints()  # the demo part of jaxvs.cli: a 6 x 4 x 3 cm L-shaped part, 9 keypoints
DT = 1.0 / 30.0
STEPS = 15  # 0.5 s of twist tracking
TWISTS = np.array(
    [
        [0.05, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, -0.04, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.05, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.3, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, -0.3, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.3],
    ]
)
AGGRESSIVE = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, 4.0],  # spin the wrist into its limit
        [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],  # dive at 1 m/s
        [0.3, -0.4, 0.5, 2.0, -3.0, 1.0],
    ]
)
AGGRESSIVE_STEPS = 90  # 3 s


@pytest.fixture(scope="module")
def mj():
    m = panda.panda_model(CFG)
    return m, mujoco.MjData(m)


@pytest.fixture(scope="module")
def trial_batch():
    sample = jax.jit(lambda k: trials.sample_batch(k, 4, jnp.asarray(X_O), K))
    return sample(jax.random.PRNGKey(7))


def _random_q(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(panda.Q_MIN, panda.Q_MAX, size=(n, 7))


# ------------------------------------------------------------------------------ kinematics


def test_flange_at_franka_ready_pose():
    """Franka's ready pose puts the flange at (0.3069, 0, 0.5903), pointing down, x at -45 deg."""
    cfg = panda.PandaConfig(camera_pos=(0.0, 0.0, 0.0))
    T = np.asarray(panda.camera_pose(jnp.asarray(panda.Q_READY), cfg))
    np.testing.assert_allclose(T[:3, 3], [0.306891, 0.0, 0.590282], atol=1e-6)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(T[:3, :3], [[s, -s, 0], [-s, -s, 0], [0, 0, -1]], atol=1e-9)


def test_model_limits_and_camera(mj):
    m, _ = mj
    np.testing.assert_allclose(m.jnt_range[:7, 0], panda.Q_MIN)
    np.testing.assert_allclose(m.jnt_range[:7, 1], panda.Q_MAX)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], panda.QDOT_MAX)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    np.testing.assert_allclose(m.cam_fovy[0], np.rad2deg(2 * np.arctan(240 / 615)), rtol=1e-6)
    np.testing.assert_allclose(m.opt.timestep, DT / 2)


def test_camera_pose_matches_mujoco(mj):
    """Our FK against ``mj_kinematics`` + ``mj_camlight`` (MuJoCo fills ``cam_x*`` in camlight):
    ``C_wc = cam_xmat diag(1, -1, -1)``; the ``camera`` site carries our frame as is."""
    m, d = mj
    qs = _random_q(20)
    T = np.asarray(jax.jit(jax.vmap(lambda q: panda.camera_pose(q, CFG)))(jnp.asarray(qs)))
    cam, site = m.camera("eye").id, m.site("camera").id
    for q, T_wc in zip(qs, T, strict=True):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        C_mj = d.cam_xmat[cam].reshape(3, 3)
        np.testing.assert_allclose(T_wc[:3, :3], C_mj @ panda.C_MJCAM_CV, atol=1e-12)
        np.testing.assert_allclose(T_wc[:3, 3], d.cam_xpos[cam], atol=1e-12)
        np.testing.assert_allclose(T_wc[:3, :3], d.site_xmat[site].reshape(3, 3), atol=1e-12)
        np.testing.assert_allclose(T_wc[:3, 3], d.site_xpos[site], atol=1e-12)
        # The MuJoCo camera looks along its -z: our optical axis.
        np.testing.assert_allclose(T_wc[:3, 2], -C_mj[:, 2], atol=1e-12)


def test_camera_jacobian_matches_mujoco_and_finite_differences(mj):
    m, d = mj
    qs = jnp.asarray(_random_q(8, seed=1))
    h = 1e-6

    def jac_and_fd(q):
        # Body twist by central differences: exp(J_c e_i 2h) ~= T(q - h e_i)^-1 T(q + h e_i).
        def column(e):
            Tp, Tm = panda.camera_pose(q + h * e, CFG), panda.camera_pose(q - h * e, CFG)
            return se3.log(se3.inverse(Tm) @ Tp) / (2 * h)

        return panda.camera_jacobian(q, CFG), jax.vmap(column)(jnp.eye(7)).T

    J, J_fd = (np.asarray(x) for x in jax.jit(jax.vmap(jac_and_fd))(qs))
    np.testing.assert_allclose(J, J_fd, atol=2e-6)
    site = m.site("camera").id
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for q, Jc in zip(np.asarray(qs), J, strict=True):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, site)
        C = d.site_xmat[site].reshape(3, 3)
        np.testing.assert_allclose(Jc, np.vstack([C.T @ jp, C.T @ jr]), atol=1e-12)


# ------------------------------------------------------------------------------ IK and worlds

FAR = se3.from_rt(jnp.eye(3), jnp.array([-2.0, 0.0, 0.0]))  # T_co: the object 2 m behind the lens


def _with_unreachable(batch):
    """The sampled trials plus one the arm cannot reach (last)."""
    far = trials.Trial(T_co=FAR, T_cdo=batch.T_cdo[0], in_view=jnp.array(False))
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), batch, far)


def _rollout(world, steps):
    def run(state, v):
        def body(s, _):
            s = world.step(s, v, DT)
            return s, (se3.inverse(world.T_co(s)), s.q, s.qdot)

        return jax.lax.scan(body, state, None, length=steps)[1]

    return run


def _near_wrist_limit(state):
    """``state`` with joint 7 0.4 rad short of its upper limit (a quick way into a limit)."""
    q = state.q.at[6].set(panda.Q_MAX[6] - 0.4)
    data = None if state.data is None else state.data.replace(qpos=q.astype(state.data.qpos.dtype))
    return dataclasses.replace(state, q=q, data=data)


def _world_runs(backend, trial_batch, twists, aggressive, steps, near_limit=False):
    """Reset every trial (IK), roll the twists out from the first trial's start and the
    aggressive commands from there (or, ``near_limit``, from near joint 7's limit), all for
    ``steps`` frames: one compiled program (one copy of the physics step) per backend."""
    world = panda.panda_world(DT, substeps=2, backend=backend, cfg=CFG)
    n = len(twists)

    @jax.jit
    def go(batch, v):
        states = jax.vmap(world.reset)(batch)
        s0 = jax.tree.map(lambda x: x[0], states)
        s_big = _near_wrist_limit(s0) if near_limit else s0
        starts = jax.tree.map(lambda a, b: jnp.stack([a] * n + [b] * (len(v) - n)), s0, s_big)
        # lax.map, not vmap: on the CPU a vmapped mjx.step can be slower (BENCHMARKS.md).
        run = _rollout(world, steps)
        rolls = jax.lax.map(lambda sv: run(*sv), (starts, v))
        return states, jax.vmap(world.T_co)(states), rolls

    v = jnp.asarray(np.concatenate([twists, aggressive]))
    states, T_co, (T_oc, q, qd) = go(_with_unreachable(trial_batch), v)
    n = len(twists)
    small = tuple(np.asarray(x[:n, :STEPS]) for x in (T_oc, q, qd))
    big = tuple(np.asarray(x[n:]) for x in (T_oc, q, qd))
    return jax.tree.map(np.asarray, states), np.asarray(T_co), small, big, twists


@pytest.fixture(scope="module")
def kinematic_runs(trial_batch):
    return _world_runs("kinematic", trial_batch, TWISTS, AGGRESSIVE, AGGRESSIVE_STEPS)


@pytest.fixture(scope="module")
def mjx_runs(trial_batch):
    # Fewer, shorter rollouts (mjx.step costs far more than the kinematic arm on the CPU); the
    # aggressive commands start near joint 7's upper limit to reach it within 20 frames.
    return _world_runs(
        "mjx", trial_batch, TWISTS[[0, 1, 2, 5]], AGGRESSIVE[[0, 2]], 20, near_limit=True
    )


@pytest.mark.slow
def test_ik_reaches_sampled_trials_and_flags_unreachable(kinematic_runs, trial_batch):
    states, T_co = kinematic_runs[0], kinematic_runs[1]
    pos, rot, ok, q = states.ik_pos_err, states.ik_rot_err, states.ik_ok, states.q
    assert np.all(pos[:-1] < 1e-3) and np.all(rot[:-1] < np.deg2rad(0.1)), (pos, rot)
    assert np.all(ok[:-1])
    assert not ok[-1] and pos[-1] > 0.5
    assert np.all(q >= panda.Q_MIN) and np.all(q <= panda.Q_MAX)
    # Reset puts the camera where the trial says: the world reports the trial's T_co.
    np.testing.assert_allclose(T_co[:-1], np.asarray(trial_batch.T_co), atol=1e-6)
    np.testing.assert_array_equal(states.qdot, 0.0)


_se3_log = jax.jit(se3.log)


def _check_twist_tracking(runs, tol_deg, ratio_range, leak):
    _, T_co, (T_oc, _, _), _, twists = runs
    for v, Ts in zip(twists, T_oc, strict=True):
        # Displacement in the initial camera frame: T_c0c = T_c0o T_oc.
        xi = np.asarray(_se3_log(jnp.asarray(T_co[0] @ Ts[-1])))
        lin = np.linalg.norm(v[:3]) > 0
        got, other = (xi[:3], xi[3:]) if lin else (xi[3:], xi[:3])
        want = v[:3] if lin else v[3:]
        cos = got @ want / np.linalg.norm(got) / np.linalg.norm(want)
        assert np.rad2deg(np.arccos(min(cos, 1.0))) < tol_deg, (v, xi)
        # The lag costs about lag / T of the distance: ratio ~ 1 - 0.03 / 0.5.
        ratio = np.linalg.norm(got) / (np.linalg.norm(want) * STEPS * DT)
        assert ratio_range[0] < ratio < ratio_range[1], (v, ratio)
        # Little of the other kind of motion (m for a rotation command, rad for a translation).
        assert np.linalg.norm(other) < leak * np.linalg.norm(got) + 1e-3, (v, xi)


def _check_limits(runs, vel_tol, approach):
    _, _, _, (_, q, qd), _ = runs
    assert np.all(q >= panda.Q_MIN) and np.all(q <= panda.Q_MAX)
    assert np.all(np.abs(qd) <= panda.QDOT_MAX * (1 + vel_tol))
    # The aggressive commands do push into a limit: the clamping is what holds them.
    dist = np.minimum(panda.Q_MAX - q, q - panda.Q_MIN).min()
    assert dist < approach
    assert np.abs(qd).max(axis=(0, 1)).max() > 0.5 * panda.QDOT_MAX.min()


def test_kinematic_pure_twist_moves_camera_as_commanded(kinematic_runs):
    _check_twist_tracking(kinematic_runs, tol_deg=2.0, ratio_range=(0.9, 0.97), leak=0.05)


def test_kinematic_limits_respected_under_aggressive_command(kinematic_runs):
    _check_limits(kinematic_runs, vel_tol=1e-9, approach=0.05)
    qd = kinematic_runs[3][2]
    assert np.all(np.abs(qd) <= CFG.velocity_fraction * panda.QDOT_MAX * (1 + 1e-9))


@pytest.mark.slow
def test_mjx_pure_twist_moves_camera_as_commanded(mjx_runs):
    """mjx.step adds the inertial coupling of the joints: a few degrees of direction error and
    some rotation during a translation (~0.3 deg per cm) while the joints accelerate."""
    _check_twist_tracking(mjx_runs, tol_deg=5.0, ratio_range=(0.8, 0.98), leak=0.3)


@pytest.mark.slow
def test_mjx_limits_respected_under_aggressive_command(mjx_runs):
    """From 0.4 rad short of joint 7's limit (20 frames): the other joints take over the spin as
    joint 7 slows into its limit; the coupled joints stay under the datasheet velocities."""
    _check_limits(mjx_runs, vel_tol=0.0, approach=0.2)


@pytest.mark.slow
def test_mjx_and_kinematic_worlds_agree(kinematic_runs, mjx_runs):
    """Same model, same commands: camera poses within 3 mm and 1 deg after 0.5 s of each twist."""
    a, b = kinematic_runs[2][0][[0, 1, 2, 5], -1], mjx_runs[2][0][:, -1]
    np.testing.assert_array_less(np.abs(a[:, :3, 3] - b[:, :3, 3]), 3e-3)
    rot = so3.log(jnp.asarray(a[:, :3, :3] @ np.swapaxes(b[:, :3, :3], -1, -2)))
    np.testing.assert_array_less(np.linalg.norm(np.asarray(rot), axis=-1), np.deg2rad(1.0))


# ------------------------------------------------------------------------------ episodes


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["kinematic", "mjx"])
def test_ekf_episode_converges_in_arm_world(backend, trial_batch):
    X_o = jnp.asarray(X_O)
    cfg = servo.EpisodeConfig(steps=200)
    controller = servo.make_controller("ekf", X_o, K, cfg.dt)
    world = panda.panda_world(cfg.dt, substeps=2, backend=backend, cfg=CFG)

    def detect(k, T_co):
        return detector.synthetic(k, T_co, X_o, K)

    trial = jax.tree.map(lambda x: x[1], trial_batch)
    ep = jax.jit(lambda k, t: servo.episode(k, t, world, detect, controller, cfg))(
        jax.random.PRNGKey(0), trial
    )
    sc = servo.score(ep, trial, X_o, 0.08, cfg)
    assert bool(sc["success"]) and bool(sc["converged"]), sc
    assert float(sc["te"]) < 5e-3 and float(sc["re"]) < np.deg2rad(2.0)
