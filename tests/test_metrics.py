"""Every MOE against a signal whose answer is known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_sim import Scenario, World
from hil_sim.metrics import (
    accel_range,
    amplitude_spectrum,
    count_collisions,
    fft_mean_frequency,
    fft_mean_magnitude,
    max_inverse_ttc,
    mean_perceived_safety,
    min_gap,
    min_perceived_safety,
    oscillation_transfer,
    oscillation_transfers,
    perceived_safety,
    rms_jerk,
    string_stability_gain,
    summarize,
    time_below_gap,
    time_to_collision,
)
from sdhl_runtime.errors import ConfigError

DT = 0.1


def sinusoid(
    amplitude: float, f0: float, periods: int, offset: float = 0.0, phase: float = 0.0
) -> np.ndarray:
    """``periods`` whole periods of A sin(2 pi f0 t + phase) + offset, sampled at DT."""
    n = round(periods / (f0 * DT))
    t = np.arange(n) * DT
    return offset + amplitude * np.sin(2 * math.pi * f0 * t + phase)


def first_order_lowpass(x: np.ndarray, alpha: float) -> np.ndarray:
    """y[n] = alpha y[n-1] + (1 - alpha) x[n]; |H(f)| = (1 - alpha) / |1 - alpha e^{-j w}|."""
    y = np.empty_like(x)
    acc = 0.0
    for n, xn in enumerate(x):
        acc = alpha * acc + (1.0 - alpha) * xn
        y[n] = acc
    return y


# -- acceleration range, spectrum ----------------------------------------------------------------------------


def test_accel_range_of_a_sinusoid_is_twice_its_amplitude() -> None:
    # 0.1 Hz at 10 Hz: 100 samples per period, the extremes fall on samples 25 and 75.
    assert accel_range(sinusoid(1.5, 0.1, 3, offset=0.4)) == pytest.approx(3.0, abs=1e-12)
    assert accel_range([0.0, -2.0, 1.0]) == 3.0


def test_amplitude_spectrum_of_a_sinusoid_peaks_at_its_amplitude_and_frequency() -> None:
    a = sinusoid(1.3, 0.25, 10, offset=0.7, phase=0.4)
    f, amp = amplitude_spectrum(a, DT)
    j = int(np.argmax(amp))
    assert f[j] == pytest.approx(0.25) and amp[j] == pytest.approx(1.3, abs=1e-12)
    assert amp[0] == pytest.approx(0.0, abs=1e-12)  # the mean is removed
    assert np.max(np.delete(amp, j)) < 1e-12


@pytest.mark.parametrize("n", [64, 200])
def test_amplitude_spectrum_scaling_at_nyquist(n: int) -> None:
    # The alternating signal is a cosine at the Nyquist frequency (even n): amplitude 1 there, not doubled.
    a = np.cos(math.pi * np.arange(n))
    f, amp = amplitude_spectrum(a, DT)
    assert f[-1] == pytest.approx(5.0) and amp[-1] == pytest.approx(1.0, abs=1e-12)
    assert np.max(amp[:-1]) < 1e-12


def test_fft_mean_frequency_and_magnitude_of_tones() -> None:
    a = sinusoid(2.0, 0.2, 8)
    n_bins = a.size // 2  # bins f > 0 of rfft for even n
    assert fft_mean_frequency(a, DT) == pytest.approx(0.2, abs=1e-12)
    assert fft_mean_magnitude(a, DT) == pytest.approx(2.0 / n_bins, abs=1e-12)
    # Two tones on bins: the magnitude-weighted mean frequency is (A1 f1 + A2 f2) / (A1 + A2).
    n = 400
    t = np.arange(n) * DT
    two = 1.0 * np.sin(2 * math.pi * 0.1 * t) + 3.0 * np.cos(2 * math.pi * 0.5 * t)
    assert fft_mean_frequency(two, DT) == pytest.approx((1.0 * 0.1 + 3.0 * 0.5) / 4.0, abs=1e-12)
    assert fft_mean_magnitude(two, DT) == pytest.approx(4.0 / (n // 2), abs=1e-12)


def test_fft_mean_frequency_of_a_constant_is_nan() -> None:
    assert math.isnan(fft_mean_frequency(np.full(50, 0.3), DT))
    assert fft_mean_magnitude(np.full(50, 0.3), DT) == 0.0


def test_oscillation_transfer_is_the_ratio_of_ranges() -> None:
    f1, f2, f3 = sinusoid(2.0, 0.1, 2), sinusoid(1.0, 0.1, 2, phase=1.0), sinusoid(0.25, 0.1, 2)
    assert oscillation_transfer(f1, f2) == pytest.approx(0.5, abs=1e-3)  # phase-shifted extremes off samples
    assert oscillation_transfers([f1, sinusoid(1.0, 0.1, 2), f3]) == pytest.approx([0.5, 0.25], abs=1e-12)
    assert oscillation_transfers([f1]) == []
    assert oscillation_transfer(np.zeros(10), f1[:10]) == math.inf
    assert math.isnan(oscillation_transfer(np.zeros(10), np.zeros(10)))


def test_rms_jerk_of_a_ramp_and_of_a_sinusoid() -> None:
    ramp = 0.5 - 1.7 * np.arange(100) * DT
    assert rms_jerk(ramp, DT) == pytest.approx(1.7, abs=1e-12)
    # Differences of A sin(w t) over whole periods: amplitude 2A sin(w dt / 2) / dt, RMS that over sqrt 2.
    A, f0 = 1.2, 0.2
    w = 2 * math.pi * f0
    a = sinusoid(A, f0, 5)
    a = np.append(a, a[0])  # close the last period so the differences cover whole periods
    assert rms_jerk(a, DT) == pytest.approx(2 * A * math.sin(w * DT / 2) / DT / math.sqrt(2), rel=1e-12)


# -- safety --------------------------------------------------------------------------------------------------


def test_ttc_of_vehicles_at_constant_speeds() -> None:
    t = np.arange(0, 40) * DT
    gap = 20.0 - (20.0 - 15.0) * t  # rear at 20 m/s, front at 15 m/s
    ttc = time_to_collision(gap, np.full_like(t, 20.0), np.full_like(t, 15.0))
    np.testing.assert_allclose(ttc, 4.0 - t, atol=1e-12)
    opening = time_to_collision([10.0, 10.0], [15.0, 15.0], [15.0, 16.0])
    assert np.all(np.isinf(opening))
    assert time_to_collision([-0.1, 0.0], [15.0, 15.0], [10.0, 20.0]).tolist() == [0.0, 0.0]


def test_perceived_safety_logistic() -> None:
    assert float(perceived_safety(2.2)) == pytest.approx(0.5, abs=1e-15)
    assert float(perceived_safety(math.inf)) == 1.0
    assert float(perceived_safety(0.0)) == pytest.approx(1.0 / (1.0 + math.exp(2.2)))
    ps = perceived_safety(np.linspace(0, 20, 201))
    assert np.all(np.diff(ps) > 0)
    with pytest.raises(ConfigError):
        perceived_safety([-1.0])


def test_min_perceived_safety_of_a_constant_speed_approach() -> None:
    t = np.arange(0, 30) * DT  # TTC falls from 4 s to 1.1 s
    gap = 20.0 - 5.0 * t
    got = min_perceived_safety(gap, np.full_like(t, 20.0), np.full_like(t, 15.0))
    assert got == pytest.approx(1.0 / (1.0 + math.exp(2.2 - (4.0 - t[-1]))), abs=1e-12)


def test_mean_perceived_safety_of_a_constant_speed_approach_then_opening() -> None:
    # closing at 5 m/s from 20 m: TTC = 4 - t for 30 samples, then 10 samples opening (TTC = inf, P_s = 1)
    t = np.arange(0, 30) * DT
    gap = np.concatenate((20.0 - 5.0 * t, np.full(10, 5.5)))
    v_rear = np.concatenate((np.full(30, 20.0), np.full(10, 14.0)))
    v_front = np.full(40, 15.0)
    expected = (np.sum(1.0 / (1.0 + np.exp(2.2 - (4.0 - t)))) + 10.0) / 40.0
    assert mean_perceived_safety(gap, v_rear, v_front) == pytest.approx(expected, abs=1e-12)
    assert mean_perceived_safety([10.0, 10.0], [15.0, 15.0], [15.0, 15.0]) == 1.0


def test_max_inverse_ttc_is_the_peak_closing_rate_over_gap() -> None:
    t = np.arange(0, 30) * DT
    gap = 20.0 - 5.0 * t  # 1/TTC = 5 / gap, largest at the last sample
    assert max_inverse_ttc(gap, np.full_like(t, 20.0), np.full_like(t, 15.0)) == pytest.approx(5.0 / gap[-1])
    assert max_inverse_ttc([10.0, 12.0], [15.0, 15.0], [16.0, 15.0]) == 0.0  # never closing
    assert max_inverse_ttc([1.0, 0.0], [15.0, 15.0], [10.0, 10.0]) == math.inf  # contact


def test_min_gap_collisions_and_time_below_gap() -> None:
    gap = np.array([10.0, 4.0, 0.0, -1.0, 3.0, 8.0, -0.5, 6.0])
    assert min_gap(gap) == -1.0
    assert count_collisions(gap) == 2
    assert count_collisions([-1.0, 2.0]) == 1 and count_collisions([1.0, 2.0]) == 0
    assert time_below_gap(gap, DT, threshold=5.0) == pytest.approx(5 * DT)
    ramp = np.linspace(10.0, 0.0, 101)  # 0.1 m per sample: 50 samples strictly below 5 m
    assert time_below_gap(ramp, DT) == pytest.approx(50 * DT)


def test_inputs_are_validated() -> None:
    with pytest.raises(ConfigError) as err:
        accel_range(np.zeros((3, 2)))
    assert err.value.field == "accel"
    with pytest.raises(ConfigError):
        min_gap([1.0, math.nan])
    with pytest.raises(ConfigError):
        time_to_collision([1.0, 2.0], [1.0], [1.0, 2.0])
    with pytest.raises(ConfigError) as err:
        rms_jerk([1.0, 2.0], 0.0)
    assert err.value.field == "dt"


# -- string stability ----------------------------------------------------------------------------------------


def test_string_stability_gain_of_a_pure_gain_and_delay() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=4000)
    y = 0.7 * np.roll(x, 3)  # three samples of delay do not change |H|
    est = string_stability_gain(x, y, DT)
    assert est.peak_gain == pytest.approx(0.7, rel=0.02)
    np.testing.assert_allclose(est.gain, 0.7, rtol=0.05)
    assert np.min(est.coherence) > 0.9


def test_string_stability_gain_follows_a_known_filter_despite_output_noise() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=20000)
    alpha = 0.8
    y = first_order_lowpass(x, alpha) + 0.05 * rng.normal(size=x.size)  # noise uncorrelated with the input
    est = string_stability_gain(x, y, DT)
    w = 2 * math.pi * est.freq * DT
    expected = (1 - alpha) / np.abs(1 - alpha * np.exp(-1j * w))
    np.testing.assert_allclose(est.gain, expected, rtol=0.08, atol=0.01)
    assert est.peak_gain == pytest.approx(float(expected.max()), rel=0.05)
    assert est.peak_frequency == pytest.approx(float(est.freq[0]))  # a low-pass peaks at the lowest frequency


def test_string_stability_gain_keeps_only_frequencies_where_the_input_has_energy() -> None:
    rng = np.random.default_rng(2)
    x = sinusoid(1.0, 0.25, 200) + 1e-3 * rng.normal(size=8000)
    y = 1.4 * x + 0.05 * rng.normal(size=x.size)
    est = string_stability_gain(x, y, DT)
    assert np.all(np.abs(est.freq - 0.25) < 0.1)  # the tone and its Hann-window neighbours only
    assert est.peak_gain == pytest.approx(1.4, rel=0.02)
    with pytest.raises(ConfigError):
        string_stability_gain(np.zeros(100), x[:100], DT)


# -- one run -------------------------------------------------------------------------------------------------


def test_summarize_a_world_run() -> None:
    w = World.from_scenario(Scenario(1, 2.0, 2.0, duration=40.0, n_followers=3, seed=4))

    def linear(world: World) -> dict[int, float]:
        # A plain constant-spacing feedback, just to have moving followers.
        return {k: 0.4 * (world.gap(k + 1) - 15.0) + 0.9 * world.range_rate(k + 1) for k in (1, 2, 3)}

    w.run(linear)
    m = summarize(w.trajectories(), t_start=10.0)
    for key in ("collisions", "min_gap", "accel_range", "min_ps", "fft_mean_magnitude", "fft_mean_frequency"):
        assert len(m[key]) == 3, key
    assert len(m["oscillation_transfer"]) == 2
    tr = w.trajectories()
    late = tr.t >= 10.0
    assert m["accel_range"][1] == accel_range(tr.a[late, 3])
    assert m["oscillation_transfer"][0] == pytest.approx(m["accel_range"][1] / m["accel_range"][0])
    assert m["collisions"] == [0, 0, 0] and min(m["min_gap"]) > 0
    assert all(0.0 < p <= 1.0 for p in m["min_ps"])
