"""The PD targets' low-pass (sim.lowpass_knots, Settings.target_lowpass), against hand-computed
values and the binomial kernel's known frequency response."""
import numpy as np

from diffphy_core import sim


def test_one_pass_on_a_hand_made_sequence():
    x = np.array([0.0, 4.0, 0.0, 0.0, 8.0])
    # interior: (x[t-1] + 2 x[t] + x[t+1]) / 4; the ends see themselves repeated
    expected = np.array([(0 + 0 + 4) / 4, (0 + 8 + 0) / 4, (4 + 0 + 0) / 4, (0 + 0 + 8) / 4, (0 + 16 + 8) / 4])
    np.testing.assert_allclose(sim.lowpass_knots(x, 1), expected)


def test_zero_passes_return_the_knots():
    x = np.random.default_rng(0).normal(size=(7, 16, 3))
    np.testing.assert_array_equal(sim.lowpass_knots(x, 0), x)


def test_ramps_pass_and_a_frame_to_frame_alternation_is_removed():
    t = np.arange(12.0)
    ramp = (0.3 + 0.02 * t)[:, None, None] * np.ones((1, 16, 3))
    # inside the window (away from the repeated ends) a ramp is unchanged
    np.testing.assert_allclose(sim.lowpass_knots(ramp, 2)[2:-2], ramp[2:-2], atol=1e-15)
    alt = ((-1.0) ** t)[:, None, None] * np.ones((1, 16, 3))
    np.testing.assert_allclose(sim.lowpass_knots(alt, 1)[1:-1], 0.0, atol=1e-15)


def test_a_sinusoid_is_scaled_by_the_binomial_kernels_gain():
    # one pass of [1, 2, 1] / 4 multiplies a sinusoid of f cycles per frame by cos^2(pi f)
    t = np.arange(200.0)
    for f in (0.05, 0.2, 0.35):
        x = np.sin(2 * np.pi * f * t + 0.3)
        y = sim.lowpass_knots(x, 3)
        np.testing.assert_allclose(y[5:-5], np.cos(np.pi * f) ** 6 * x[5:-5], atol=1e-12)
