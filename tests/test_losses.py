"""Losses on hand-computed cases."""
import jax.numpy as jnp
import numpy as np

from diffphy_core import losses, quat


def test_root_loss_mean_squared_distance():
    a = jnp.zeros((2, 3))
    b = jnp.array([[0.3, 0.0, 0.4], [0.0, 0.0, 0.0]])  # distances 0.5 and 0
    assert np.isclose(float(losses.root_loss(a, b)), (0.25 + 0.0) / 2)


def test_joint_loss_is_half_angle_and_masks_frames():
    # joint 0 rotated by 0.6 rad about z in frame 0 -> arccos(|q.q̄|) = 0.3; frame 1 is masked
    q_kin = jnp.asarray(quat.identity((2, 2)))
    q_sim = q_kin.at[0, 0].set(jnp.array([np.cos(0.3), 0, 0, np.sin(0.3)]))
    q_sim = q_sim.at[1, 1].set(jnp.array([0.0, 1.0, 0, 0]))  # 180 degrees, but masked
    val = float(losses.joint_loss(q_sim, q_kin, jnp.array([1.0, 0.0])))
    assert np.isclose(val, (0.3 + 0.0) / 2, atol=1e-6)
    # sign of the quaternion does not matter (|q.q̄|)
    val2 = float(losses.joint_loss(-q_sim, q_kin, jnp.array([1.0, 0.0])))
    assert np.isclose(val2, val, atol=1e-6)


def test_image_loss_confidence_weighted_pixels():
    # camera = world; fx = fy = 100, centre (50, 50); a point at (0.1, 0, 1) projects to (60, 50)
    pts = jnp.array([[[0.1, 0.0, 1.0], [0.0, 0.0, 2.0]]])
    kp = jnp.array([[[63.0, 54.0], [50.0, 50.0]]])  # errors: 3-4-5 -> 25 px^2, and 0
    conf = jnp.array([[1.0, 3.0 / 4.0]])
    K = jnp.array([100.0, 100.0, 50.0, 50.0])
    val = float(losses.image_loss(pts, kp, conf, jnp.ones(1), jnp.eye(4), K))
    assert np.isclose(val, (1.0 * 25 + 0.75 * 0) / 1.75)
    # an undetected (NaN) keypoint with confidence 0 contributes nothing
    kp_nan = kp.at[0, 1].set(jnp.nan)
    val_nan = float(losses.image_loss(pts, kp_nan, conf.at[0, 1].set(0.0), jnp.ones(1), jnp.eye(4), K))
    assert np.isclose(val_nan, 25.0)


def test_limit_loss_squared_violation():
    lim = np.zeros((16, 3, 2))
    lim[..., 0], lim[..., 1] = -1.0, 1.0
    rv = np.zeros((1, 16, 3))
    rv[0, 2, 1] = 1.5  # 0.5 over the upper limit
    rv[0, 5, 0] = -1.2  # 0.2 under the lower limit
    val = float(losses.limit_loss(jnp.asarray(quat.exp(rv)), jnp.asarray(lim)))
    assert np.isclose(val, (0.25 + 0.04) / 48, atol=1e-8)


def test_total_loss_uses_paper_weights():
    w = losses.LossWeights()
    assert (w.root, w.joint, w.image, w.limit) == (10.0, 0.1, 0.01, 0.01)
    t = {"root": 1.0, "joint": 2.0, "image": 3.0, "limit": 4.0}
    assert np.isclose(float(losses.total_loss(t, w)), 10 + 0.2 + 0.03 + 0.04)


def test_root_velocity_loss_compares_frame_differences_not_instants():
    """L_rv on a hand-made case: at 10 fps (half span 1 frame) a root moving 1 m/s along x against
    a kinematic root moving 1 m/s along x with a 5 cm sidestep at frame 2. Central differences of
    the sidestep: frame 1 sees +0.05 m over 0.2 s (0.25 m/s in y), frame 3 sees -0.25 m/s, frame 2
    none; the ends (one-sided over 0.1 s) none. Mean over 5 frames of |dv|^2 = 2 * 0.0625 / 5."""
    t = np.arange(5) * 0.1
    sim = np.stack([t, 0 * t, 0 * t], 1)
    kin = sim.copy()
    kin[2, 1] = 0.05
    got = float(losses.root_velocity_loss(jnp.asarray(sim), jnp.asarray(kin), 0.1))
    np.testing.assert_allclose(got, 2 * 0.25 ** 2 / 5, rtol=1e-12)
    # the same track shifted in space has no velocity error
    assert float(losses.root_velocity_loss(jnp.asarray(sim + 0.3), jnp.asarray(sim), 0.1)) < 1e-28


def test_jerk_loss_hand_case_and_across_a_join():
    # one landmark moving as t^3 along x (m): third differences of t^3 are 6 at every frame
    t = np.arange(7.0)
    x = np.zeros((7, 1, 3))
    x[:, 0, 0] = t ** 3
    assert np.isclose(float(losses.jerk_loss(jnp.asarray(x))), 36.0)
    # a jerk at the join only (a window starting at frame 2, the motion bending there): seen only
    # with the two frames before it
    y = np.zeros((7, 1, 3))
    y[2:, 0, 0] = np.arange(5.0)  # still until frame 2, then 1 m per frame: a = 1 at frame 2
    window, before = jnp.asarray(y[2:]), jnp.asarray(y[:2])
    assert float(losses.jerk_loss(window)) == 0.0  # inside the window the motion is a ramp
    assert float(losses.jerk_loss(window, before, 0.0)) == 0.0
    # with the two frames before: terms (a2 - a1)^2 = 1 and (a3 - a2)^2 = 1, then two zeros
    assert np.isclose(float(losses.jerk_loss(window, before, 1.0)), 2.0 / 4.0)
    # and it is the whole clip's loss, cut anywhere
    assert np.isclose(float(losses.jerk_loss(window, before, 1.0)), float(losses.jerk_loss(jnp.asarray(y))))


def test_an_impact_costs_the_same_jerk_at_30_and_60_fps():
    """A step in acceleration (a foot strike: still, then 3 m/s^2 from t = 1 s), sampled at 30 and
    at 60 fps. L_v differences over the reference spacing (two frames at 60 fps), so the two
    rates agree to the share of terms that see the step (10 %); single-frame third differences,
    rescaled by rate_scale as smooth motion is, made it cost twice as much at 60 fps."""
    def strike(fps):
        t = np.arange(int(round(2.0 * fps)) + 1) / fps
        x = np.zeros((t.size, 1, 3))
        x[:, 0, 2] = np.where(t >= 1.0, 0.5 * 3.0 * (t - 1.0) ** 2, 0.0)  # m
        return x

    at30 = float(losses.jerk_loss(jnp.asarray(strike(30.0)), frame_dt_s=1.0 / 30.0))
    at60 = float(losses.jerk_loss(jnp.asarray(strike(60.0)), frame_dt_s=1.0 / 60.0))
    assert losses.reference_lag(1.0 / 60.0) == 2 and losses.reference_lag(1.0 / 30.0) == 1
    np.testing.assert_allclose(at60, at30, rtol=0.15)
    x = strike(60.0)
    a = x[2:] - 2 * x[1:-1] + x[:-2]
    single_frame = float(np.mean(np.sum((a[1:] - a[:-1]) ** 2, axis=(-1, -2)))) * losses.rate_scale(1.0 / 60.0, 3)
    assert single_frame > 1.7 * at30


def test_difference_terms_mean_the_same_at_any_frame_rate():
    """One smooth motion sampled at 30 and at 60 fps: L_v (a cubic, constant third differences),
    L_a (a quadratic, constant second differences) and L_s (a foot on the floor sliding at a
    constant speed) are equal at both rates once given the frame spacing, by hand: 36 dt^6,
    4 dt^4 and v^2 dt^2 with dt = 1/30 s; at 30 fps (7 steps of 1/210 s) they are bit for bit the
    per-frame values."""
    ref = 1.0 / 30.0
    for fps in (30.0, 60.0, 25.0):
        dt = 7 * (1.0 / (7 * fps))  # a frame of whole simulation steps, as the window plan makes it
        t = np.arange(12) * dt
        x = np.zeros((12, 1, 3))
        x[:, 0, 0] = t ** 3  # m
        np.testing.assert_allclose(float(losses.jerk_loss(jnp.asarray(x), frame_dt_s=dt)), 36 * ref ** 6, rtol=1e-6)
        knots = np.zeros((12, 16, 3))
        knots[:, 0, 0] = t ** 2  # rad
        np.testing.assert_allclose(float(losses.smooth_loss(jnp.asarray(knots), frame_dt_s=dt)), 4 * ref ** 4, rtol=1e-6)
        feet = np.zeros((12, 1, 3))  # one foot point on the floor (z = 0), 0.5 m/s along x
        feet[:, 0, 0] = 0.5 * t
        c = 1.0 / (1.0 + np.exp(-losses.SLIDE_BAND_M / losses.SLIDE_SOFTNESS_M))  # its contact weight at z = 0
        np.testing.assert_allclose(float(losses.slide_loss(jnp.asarray(feet), frame_dt_s=dt)),
                                   c * c * (0.5 * ref) ** 2, rtol=1e-6)
        if fps == 30.0:
            assert float(losses.jerk_loss(jnp.asarray(x), frame_dt_s=dt)) == float(losses.jerk_loss(jnp.asarray(x)))
            assert float(losses.slide_loss(jnp.asarray(feet), frame_dt_s=dt)) == float(losses.slide_loss(jnp.asarray(feet)))
    assert losses.rate_scale(1.0 / 60.0, 3) == 64.0 and losses.rate_scale(7 * (1.0 / 210.0), 2) == 1.0
