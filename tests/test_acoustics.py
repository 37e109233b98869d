import numpy as np
import pytest

from bpc_rt.acoustics import (box_eigenfrequencies, impulse_responses, mean_attenuation_db,
                              optimal_command, sphere_eigenfrequencies, spherical_bessel_zeros,
                              transfer_matrix)


def test_sphere_eigenfrequencies_paper():
    f, order = sphere_eigenfrequencies(0.30, 340.0, 1000.0, with_order=True)
    assert f[0] == pytest.approx(566.7, rel=0.005)
    assert f[1] == pytest.approx(810.5, rel=0.005)
    assert order.tolist() == [0, 1]
    # the paper's k c / 2a are among them
    f2 = sphere_eigenfrequencies(0.30, 340.0, 1200.0)
    assert np.min(np.abs(f2 - 2 * 340 / 0.6)) < 1e-6


def test_bessel_zeros_known_values():
    np.testing.assert_allclose(spherical_bessel_zeros(0, 10.0), [np.pi, 2 * np.pi, 3 * np.pi])
    assert spherical_bessel_zeros(1, 5.0)[0] == pytest.approx(4.493409457909064, abs=1e-9)
    assert spherical_bessel_zeros(2, 6.0)[0] == pytest.approx(5.763459196894550, abs=1e-9)


def test_box_eigenfrequencies_formula():
    f = box_eigenfrequencies(1.0, 2.0, 3.0, 343.0, 400.0)
    exp = 0.5 * 343.0 * np.sqrt(1 + 1 / 4 + 1 / 9)
    assert f[0] == pytest.approx(exp)
    assert box_eigenfrequencies(1.0, 1.0, 1.0, 340.0, 290.0).size == 0


def test_transfer_matrix_monopole():
    G = transfer_matrix(np.array([[1.0, 0, 0]]), np.array([[0.0, 0, 0]]), [0.0, 170.0], 340.0)
    assert G.shape == (2, 1, 1)
    assert G[0, 0, 0] == pytest.approx(1.0)
    assert G[1, 0, 0] == pytest.approx(np.exp(-1j * np.pi))  # k r = pi


def test_impulse_response_integer_delay():
    # r chosen so that r / c * fs = 5 samples exactly: a pulse of height 1/r at tap 5
    fs, c = 2048.0, 340.0
    r = 5 * c / fs
    h = impulse_responses(np.array([[r, 0, 0]]), np.zeros((1, 3)), fs=fs, c=c, n_taps=32)
    assert h.shape == (1, 1, 32)
    assert int(np.argmax(h[0, 0])) == 5
    assert h[0, 0, 5] == pytest.approx(1.0 / r, rel=1e-9)
    assert np.abs(np.delete(h[0, 0], 5)).max() < 1e-9


def test_impulse_response_fractional_delay_matches_transfer():
    fs, c, nfft = 2048.0, 340.0, 1024
    pts, src = np.array([[0.37, 0.1, 0.0]]), np.array([[0.0, 0.0, 0.05]])
    f = np.array([100.0, 300.0, 500.0])  # on the DFT grid: exact with every tap kept
    ref = transfer_matrix(pts, src, f, c)[:, 0, 0]
    full = impulse_responses(pts, src, fs=fs, c=c, n_taps=nfft, fft_size=nfft)[0, 0]
    H = np.exp(-2j * np.pi * f[:, None] / fs * np.arange(nfft)) @ full
    np.testing.assert_allclose(H, ref, rtol=1e-9)
    # the paper's truncation to 256 taps of 8192 bins: a fractional delay's tail is cut
    short = impulse_responses(pts, src, fs=fs, c=c, n_taps=256)[0, 0]
    H = np.exp(-2j * np.pi * f[:, None] / fs * np.arange(256)) @ short
    err = np.abs(H - ref) / np.abs(ref)
    assert err.max() < 0.1


def test_optimal_command_exact_and_regularised():
    rng = np.random.default_rng(1)
    G = rng.standard_normal((3, 5, 5)) + 1j * rng.standard_normal((3, 5, 5))
    p0 = rng.standard_normal((3, 5)) + 1j * rng.standard_normal((3, 5))
    u = optimal_command(G, p0, 0.0)
    np.testing.assert_allclose(p0 + (G @ u[..., None])[..., 0], 0.0, atol=1e-10)
    u9 = optimal_command(G, p0, 0.9)
    ref = -np.linalg.solve(np.conj(G.transpose(0, 2, 1)) @ G + 0.9 * np.eye(5),
                           np.conj(G.transpose(0, 2, 1)) @ p0[..., None])[..., 0]
    np.testing.assert_allclose(u9, ref, rtol=1e-10)
    assert np.linalg.norm(optimal_command(G, p0, 1e9)) < 1e-6


def test_mean_attenuation_db():
    a = mean_attenuation_db(np.array([[1.0, 1.0]]), np.array([[0.1, 0.01]]))
    assert a[0] == pytest.approx(30.0)


@pytest.mark.parametrize("fft_size,fs,n_taps,delay", [
    (8192, 2048.0, 256, 16), (1023, 8000.0, 300, 0),
    (64, 48000.0, 64, 3.5), (4096, 44100.0, 1024, 0)])
def test_impulse_responses_closed_form_equals_the_fft(fft_size, fs, n_taps, delay):
    from reference_acoustics import impulse_responses_fft
    rng = np.random.default_rng(fft_size)
    pts = rng.normal(size=(5, 3))
    src = rng.normal(size=(4, 3)) * 3.0
    src[0] = pts[0] + [340.0 / fs * 7, 0, 0]           # an exact integer delay: u = 0 at a tap
    h = impulse_responses(pts, src, fs=fs, c=340.0, n_taps=n_taps, fft_size=fft_size,
                          delay_samples=delay)
    ref = impulse_responses_fft(pts, src, fs, 340.0, n_taps, fft_size, delay)
    assert h.shape == (5, 4, n_taps) and h.flags.c_contiguous
    np.testing.assert_allclose(h, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_bessel_zeros_none_below_the_order():
    # j_n has no zero below n; near x = 0 a high order underflows to 0, which is no zero
    z = spherical_bessel_zeros(100, 128.0)
    assert len(z) == 4 and (z > 100).all()
    assert z[0] == pytest.approx(109.35013, abs=1e-4)
