"""The simulator's FMCW TDM-MIMO signal model and receiver (docs/design.md §3, §9).

References: a direct per-sample evaluation of the docs/design.md §3 formula, the radar module's
cube and calibration (written and read back through the calib files), the closed-form bins of a
point target (range c fs / 2 S N per bin, Doppler aliasing at +-lambda_D / 4 T_loop, lambda_D
the wavelength at the centre of the sampled sweep, f0 + S N / 2 fs).
"""

import numpy as np
import pytest
import scipy.stats

from egovel_jax.coloradar import read_calib, write_calib
from egovel_jax.coloradar.types import SPEED_OF_LIGHT as C
from egovel_jax.radar import (
    CubeConfig,
    make_cube_fn,
    phase_frequency_correction,
    range_axis,
    ti_cascade_calib,
    velocity_axis,
    virtual_array_positions,
    window,
)
from egovel_jax.sim.calib import simulated_calib
from egovel_jax.sim.fmcw import Receiver, Workspace, gaussian_float32, radar_geometry, synthesize

CALIB, RECEIVER_MODEL = simulated_calib()
GEOM = radar_geometry(CALIB)
WF = CALIB.waveform
L, M, Q, N = GEOM.num_loops, GEOM.num_tx, GEOM.num_rx, GEOM.num_samples


def direct_formula(path_length, amp, u_tx, u_rx, per_slot_beat: bool):
    """docs/design.md §3 sample by sample: beat tone, Doppler phase at each chirp start, array
    phase.

    per_slot_beat=True uses each chirp's own path length in the beat tone (the exact formula);
    False the simulator's documented approximation: the loop-mean length in the beat tone plus
    each slot's offset from it evaluated at the centre sample N / 2.
    """
    n = np.arange(N)
    lam = C / WF.start_frequency
    rate = (path_length[:, -1] - path_length[:, 0]) / (GEOM.slot_offsets[-1] - GEOM.slot_offsets[0])
    d = CALIB.antenna.element_spacing
    tx = CALIB.antenna.tx_positions * d
    rx = CALIB.antenna.rx_positions * d
    x = np.zeros((M, Q, L, N), complex)
    for k in range(amp.size):
        for l in range(L):
            for m in range(M):
                length = path_length[k, l * M + m]
                beat_len = length if per_slot_beat else path_length[k, l * M : (l + 1) * M].mean()
                fb = WF.frequency_slope * beat_len / C + rate[k] / lam
                centre = (
                    0.0
                    if per_slot_beat
                    else 2
                    * np.pi
                    * WF.frequency_slope
                    * (length - beat_len)
                    / C
                    * (N / 2)
                    / WF.adc_sample_frequency
                )
                ph_tx = 2 * np.pi / lam * (u_tx[k, 1] * tx[m, 0] + u_tx[k, 2] * tx[m, 1])
                ph_rx = 2 * np.pi / lam * (u_rx[k, 1] * rx[:, 0] + u_rx[k, 2] * rx[:, 1])
                phase = (
                    2 * np.pi * fb * n[None, :] / WF.adc_sample_frequency
                    + 2 * np.pi * WF.start_frequency * length / C
                    + ph_tx
                    + ph_rx[:, None]
                    + centre
                )
                x[m, :, l, :] += amp[k] * np.exp(1j * phase)
    return x


def random_paths(rng, k, speed):
    u_tx = rng.normal(size=(k, 3))
    u_tx[:, 0] = np.abs(u_tx[:, 0]) + 1.0
    u_tx /= np.linalg.norm(u_tx, axis=1, keepdims=True)
    u_rx = rng.normal(size=(k, 3))
    u_rx[:, 0] = np.abs(u_rx[:, 0]) + 1.0
    u_rx /= np.linalg.norm(u_rx, axis=1, keepdims=True)
    amp = rng.normal(size=k) + 1j * rng.normal(size=k)
    r0 = rng.uniform(1.0, 14.0, k)
    v = rng.uniform(-speed, speed, k)
    path_length = 2 * (r0[:, None] + v[:, None] * GEOM.slot_offsets[None, :])
    return path_length, amp, u_tx, u_rx


def test_synthesis_equals_direct_formula(rng):
    pl, amp, u_tx, u_rx = random_paths(rng, 4, 6.0)
    ref = direct_formula(pl, amp, u_tx, u_rx, per_slot_beat=False)
    for ws in (None, Workspace(GEOM, 8)):
        x = synthesize(GEOM, pl, amp, u_tx, u_rx, ws)
        assert x.shape == (M, Q, L, N) and x.dtype == np.complex64
        np.testing.assert_allclose(x, ref, atol=2e-5 * np.abs(ref).max())


def test_loop_mean_beat_approximation_is_within_its_documented_bound(rng):
    # A static platform and static targets: path lengths constant, the two formulas coincide.
    pl, amp, u_tx, u_rx = random_paths(rng, 3, 0.0)
    exact = direct_formula(pl, amp, u_tx, u_rx, per_slot_beat=True)
    np.testing.assert_allclose(
        synthesize(GEOM, pl, amp, u_tx, u_rx), exact, atol=2e-5 * np.abs(exact).max()
    )
    # At 6 m/s the beat tone of TX m differs from the loop mean by S 2 v (m - 5.5) Tc / c; what
    # is left after the centre-sample correction is a zero-mean phase ramp of at most +-0.07 rad.
    pl, amp, u_tx, u_rx = random_paths(rng, 3, 6.0)
    exact = direct_formula(pl, amp, u_tx, u_rx, per_slot_beat=True)
    x = synthesize(GEOM, pl, amp, u_tx, u_rx)
    err = x - exact
    rel_rms = np.sqrt(np.mean(np.abs(err) ** 2) / np.mean(np.abs(exact) ** 2))
    assert 1e-3 < rel_rms < 0.03
    # The phase at the range peak, which carries Doppler and angle, is the exact one.
    win = window("blackman", N)
    for k in range(3):
        one = [a[k : k + 1] for a in (pl, amp, u_tx, u_rx)]
        xe = direct_formula(*one, per_slot_beat=True)
        xs = synthesize(GEOM, *one)
        rb = int(round(pl[k, 0] / 2 / WF.range_resolution))
        pe = np.fft.fft(xe * win, axis=-1)[..., rb - 1 : rb + 2].sum(-1)
        ps = np.fft.fft(xs * win, axis=-1)[..., rb - 1 : rb + 2].sum(-1)
        assert np.abs(np.angle(ps / pe)).max() < 1e-3


def test_workspace_rejects_too_many_paths(rng):
    pl, amp, u_tx, u_rx = random_paths(rng, 5, 1.0)
    with pytest.raises(ValueError, match="5 paths, the workspace holds 4"):
        synthesize(GEOM, pl, amp, u_tx, u_rx, Workspace(GEOM, 4))
    with pytest.raises(ValueError, match="expected path_length"):
        synthesize(GEOM, pl[:, :10], amp, u_tx, u_rx)


def _point_target_frame(position, platform_velocity, amplitude=60.0):
    """ADC of one static point seen from a radar moving at constant velocity (radar = world)."""
    p = np.asarray(position, float)
    radar = GEOM.slot_offsets[:, None] * np.asarray(platform_velocity, float)[None, :]
    path_length = 2 * np.linalg.norm(p[None, :] - radar, axis=1)[None, :]
    mid = GEOM.slot_offsets.size // 2
    u = (p - radar[mid]) / np.linalg.norm(p - radar[mid])
    return synthesize(GEOM, path_length, np.array([amplitude + 0j]), u[None], u[None]), u


def _expected_bins(position, platform_velocity, cube_config):
    p = np.asarray(position, float)
    u = p / np.linalg.norm(p)
    r = np.linalg.norm(p)
    radial = -u @ np.asarray(platform_velocity, float)  # range rate, receding > 0
    lam = C / WF.start_frequency  # array phase: docs/design.md §3's lambda = c / f0
    # Doppler: the range peak's phase follows the centre of the sampled sweep, f0 + S N / 2 fs.
    lam_d = C / (WF.start_frequency + WF.frequency_slope * N / (2 * WF.adc_sample_frequency))
    range_bin = int(round(r / WF.range_resolution))
    cycles = 2 * radial * WF.loop_period / lam_d  # Doppler phase per loop, in cycles
    wrapped = (cycles + 0.5) % 1.0 - 0.5
    doppler_bin = (int(round(wrapped * L)) + L // 2) % L
    # Channel phase: array term plus the TDM-MIMO Doppler phase of TX slot m, tx-major order.
    pos = virtual_array_positions(CALIB.antenna)
    tx_of = np.repeat(np.arange(M), Q)
    steer = np.exp(
        1j * (2 * np.pi / lam * (pos @ u) + 4 * np.pi * radial * tx_of * WF.chirp_period / lam_d)
    )
    profile = np.abs(np.fft.fftshift(np.fft.fft(steer)))
    return range_bin, doppler_bin, int(np.argmax(profile)), profile, radial


@pytest.mark.parametrize(
    "position, velocity",
    [
        ((6.0, 1.5, 0.2), (1.0, 0.0, 0.0)),  # slow, off boresight
        ((4.0, -2.2, -0.4), (0.0, 0.6, 0.0)),  # sideways motion
        ((8.0, 0.0, 0.0), (3.0, 0.0, 0.0)),  # 3 m/s closing on boresight: aliased
        ((5.0, 3.0, 0.5), (2.6, 2.0, 0.0)),  # 3 m/s radial at 31 degrees: aliased
    ],
)
def test_point_scatterer_peaks_at_theoretical_bins(tmp_path, position, velocity):
    """Through the full receiver (errors, coupling, noise, int16) and the calib files."""
    config = CubeConfig()
    x, _ = _point_target_frame(position, velocity)
    frame = Receiver(RECEIVER_MODEL)(x, np.random.default_rng(3))
    write_calib(tmp_path / "calib", CALIB)
    cube = np.asarray(make_cube_fn(read_calib(tmp_path / "calib"), config)(frame[None]))[0]
    peak = tuple(int(i) for i in np.unravel_index(np.argmax(np.abs(cube)), cube.shape))
    rb, db, ab, profile, radial = _expected_bins(position, velocity, config)
    assert peak[0] == pytest.approx(rb, abs=1)  # a range not on a bin centre may round over
    assert peak[1] == db
    assert peak[2] == ab
    # The whole angle profile at the peak matches the steering-vector spectrum.
    got = np.abs(cube[peak[0], peak[1]])
    assert np.corrcoef(got, profile)[0, 1] > 0.99
    # Aliasing: the Doppler axis reads the true radial speed modulo 2 v_max.
    v_axis = velocity_axis(WF)
    v_max = WF.max_unambiguous_velocity
    alias = (radial + v_max) % (2 * v_max) - v_max
    assert abs(v_axis[peak[1]] - alias) <= WF.velocity_resolution / 2 + 1e-9
    assert abs(range_axis(WF)[peak[0]] - np.linalg.norm(position)) < 1.5 * WF.range_resolution
    if abs(radial) > v_max:
        assert abs(v_axis[peak[1]] - radial) > 2.0  # the true speed is not what the board shows


def test_three_metres_per_second_alias_value():
    # Unambiguous +-lambda_D / (4 T_loop) = +-1.995 m/s (docs/design.md §3's 2.02 uses c / f0);
    # -3 m/s (closing) appears at -3 + 2 v_max ~ +0.99 m/s.
    v_max = WF.max_unambiguous_velocity
    assert v_max == pytest.approx(1.995, abs=0.002)
    _, db, _, _, radial = _expected_bins((8.0, 0.0, 0.0), (3.0, 0.0, 0.0), CubeConfig())
    assert radial == pytest.approx(-3.0)
    assert velocity_axis(WF)[db] == pytest.approx(-3.0 + 2 * v_max, abs=WF.velocity_resolution)


def test_beamformer_recovers_direction_after_tdm_compensation():
    """Independent of the cube: a matched filter over directions peaks at the true one."""
    position, velocity = (6.0, 2.0, 0.6), (1.5, 0.0, 0.0)
    x, u = _point_target_frame(position, velocity)
    rb = int(round(np.linalg.norm(position) / WF.range_resolution))
    spec = np.fft.fft(x * window("hann", N), axis=-1)[..., rb]  # (M, Q, L)
    lam = C / WF.start_frequency
    lam_d = C / WF.doppler_frequency
    radial = -u @ np.asarray(velocity)
    snap = (
        spec.sum(axis=-1)
        * np.exp(-1j * 4 * np.pi * radial * np.arange(M) * WF.chirp_period / lam_d)[:, None]
    ).ravel()
    pos = virtual_array_positions(CALIB.antenna)
    az = np.deg2rad(np.linspace(-40, 40, 321))
    el = np.deg2rad(np.linspace(-15, 15, 61))
    A, E = np.meshgrid(az, el, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    power = np.abs(np.exp(-1j * 2 * np.pi / lam * dirs @ pos.T) @ snap)
    best = dirs[np.argmax(power)]
    assert np.degrees(np.arccos(np.clip(best @ u, -1, 1))) < 0.5


def test_receiver_errors_are_the_inverse_of_the_design_correction(tmp_path):
    """What the signal gets is exactly what the files tell the preprocessing to undo."""
    write_calib(tmp_path / "calib", CALIB)
    disk = read_calib(tmp_path / "calib")
    corr = phase_frequency_correction(disk.phase_frequency, disk.waveform)
    np.testing.assert_allclose(corr * RECEIVER_MODEL.error_factor(), 1.0, atol=1e-12)
    assert np.ptp(np.abs(RECEIVER_MODEL.gain)) > 0.3  # real gain errors, not identity
    assert np.ptp(RECEIVER_MODEL.frequency_offset) > 0.3  # and frequency errors of ~1 bin
    # The calibration was measured with another chirp: docs/design.md §3's scaling is exercised.
    assert disk.phase_frequency.frequency_slope != disk.waveform.frequency_slope
    # Coupling: the file holds the windowed range FFT of the leakage the signal carries.
    win = window(CubeConfig().range_window, N)
    np.testing.assert_allclose(
        disk.coupling.data, np.fft.fft(RECEIVER_MODEL.coupling * win, axis=-1), rtol=1e-9, atol=1e-9
    )


def test_calibrated_cube_equals_error_free_cube(rng):
    """Errors + coupling in the signal, removed by the cube's calibration: same cube."""
    pl, amp, u_tx, u_rx = random_paths(rng, 20, 3.0)
    x = synthesize(GEOM, pl, 30 * amp, u_tx, u_rx)
    raw = Receiver(RECEIVER_MODEL, thermal_noise=False)(x, None)
    clean = Receiver(RECEIVER_MODEL, channel_errors=False, thermal_noise=False)(x, None)
    cube_raw = np.asarray(make_cube_fn(CALIB)(raw[None]))[0]
    cube_clean = np.asarray(make_cube_fn(ti_cascade_calib())(clean[None]))[0]
    # Only the int16 rounding differs: 1/12 count^2 per I and Q, amplified by 1/|gain| when the
    # calibration undoes the channel gain, against the signal power.
    rounding = np.sqrt(np.mean(1 / 6 / np.abs(RECEIVER_MODEL.gain) ** 2) / np.mean(np.abs(x) ** 2))
    rel = np.linalg.norm(cube_raw - cube_clean) / np.linalg.norm(cube_clean)
    assert rel < 2.0 * rounding
    # Without calibration the same frame is badly off: the errors are real.
    cube_uncal = np.asarray(make_cube_fn(ti_cascade_calib())(raw[None]))[0]
    assert np.linalg.norm(cube_uncal - cube_clean) / np.linalg.norm(cube_clean) > 0.5


def test_thermal_noise_level_and_quantisation():
    zero = np.zeros((M, Q, L, N), np.complex64)
    frame = Receiver(RECEIVER_MODEL, channel_errors=False)(zero, np.random.default_rng(0))
    assert frame.dtype == np.int16 and frame.shape == (M, Q, L, N, 2)
    x = frame.astype(float)
    # Rounding adds 1/12 count^2 to the noise variance.
    assert x.std() == pytest.approx(np.sqrt(RECEIVER_MODEL.noise_std**2 + 1 / 12), rel=0.01)
    assert abs(x.mean()) < 0.05
    g = gaussian_float32(np.random.default_rng(1), (400_000,), 2.0).astype(float)
    assert g.std() == pytest.approx(2.0, rel=0.01)
    kurt = np.mean((g - g.mean()) ** 4) / g.var() ** 2
    assert kurt == pytest.approx(3.0, abs=0.05)  # Gaussian, not uniform (1.8) or Laplace (6)
    # The whole distribution, against scipy's normal CDF (the two halves, cosine and sine).
    for part in (g[:200_000], g[200_000:]):
        assert scipy.stats.kstest(part / 2.0, "norm").pvalue > 1e-3
    assert abs(np.corrcoef(g[:200_000], g[200_000:])[0, 1]) < 0.01  # I and Q uncorrelated
    with pytest.raises(ValueError, match="needs a random generator"):
        Receiver(RECEIVER_MODEL)(zero, None)


@pytest.mark.parametrize("doppler_sign", [1, -1])
def test_range_peak_phase_advances_with_the_carrier_of_the_doppler_sign(doppler_sign):
    """docs/design.md §3's formula with s_d on its 2 pi f0 tau term: a range peak's phase
    advances from loop to loop *and* from TX slot to TX slot with s_d f0 + S N / (2 fs)
    (`Waveform.doppler_frequency_for`: 78.26 GHz, or 75.74 GHz at s_d = -1), measured here
    from the synthesized samples of one target on a range-bin centre."""
    from egovel_jax.coloradar.types import RadarConventions

    r0 = 40 * WF.range_resolution  # on a bin centre: the range FFT adds no off-bin phase
    v = 0.8  # m/s receding
    path_length = (2 * (r0 + v * GEOM.slot_offsets))[None, :]
    u = np.array([[1.0, 0.0, 0.0]])
    conv = RadarConventions(doppler_sign=doppler_sign)
    x = synthesize(GEOM, path_length, np.array([50.0 + 0j]), u, u, conventions=conv)
    peak = np.fft.fft(x, axis=-1)[..., 40]  # (M, Q, L)
    f_d = WF.start_frequency + doppler_sign * WF.frequency_slope * N / (2 * WF.adc_sample_frequency)
    assert WF.doppler_frequency_for(doppler_sign) == pytest.approx(f_d, rel=1e-15)
    expected_loop = doppler_sign * 2 * np.pi * f_d * 2 * v * WF.loop_period / C
    loop_step = np.angle(peak[0, 0, 1:] * np.conj(peak[0, 0, :-1]))
    np.testing.assert_allclose(loop_step, expected_loop, atol=2e-3)
    expected_slot = doppler_sign * 2 * np.pi * f_d * 2 * v * WF.chirp_period / C
    slot_step = np.angle(peak[1:, 0, 0] * np.conj(peak[:-1, 0, 0]))  # boresight: no array phase
    np.testing.assert_allclose(slot_step, expected_slot, atol=2e-3)
    assert abs(expected_loop) > 20 * 2e-3  # the carriers differ by 3.3 %: the test tells them apart
    assert WF.doppler_wavelength_for(-1) / WF.doppler_wavelength == pytest.approx(
        WF.doppler_frequency / WF.doppler_frequency_for(-1), rel=1e-15
    )
