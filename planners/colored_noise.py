"""Temporally correlated ("coloured") Gaussian noise along the horizon, for iCEM.

Noise with power spectral density proportional to ``1 / f**beta``: beta = 0 is
white noise, beta = 2 is Brownian-like, larger beta gives smoother action
sequences. It is synthesised in the frequency domain: independent complex
Gaussians scaled by ``f**(-beta/2)``, transformed back with an inverse real FFT,
then divided by the exact (analytic) standard deviation so that every entry is
marginally N(0, 1).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from planners.random_streams import ProblemStreams


def _spectral_scales(horizon: int, beta: float, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, float]:
    """Per-frequency scales for (real, imag) parts, (F, 2), and the time-domain std."""
    n_freq = horizon // 2 + 1
    freqs = torch.arange(n_freq, dtype=torch.float64) / horizon
    # The DC term has no finite 1/f weight; give it the lowest non-zero frequency's.
    freqs[0] = 1.0 / horizon
    amplitude = freqs ** (-beta / 2.0)
    scales = torch.stack([amplitude, amplitude], dim=1)
    # DC (and Nyquist, for even horizons) are real-valued: no imaginary part, and
    # sqrt(2) on the real part so that beta = 0 gives exactly white noise.
    real_bins = [0] + ([n_freq - 1] if horizon % 2 == 0 and n_freq > 1 else [])
    for k in real_bins:
        scales[k, 0] *= math.sqrt(2.0)
        scales[k, 1] = 0.0
    # irfft (norm="backward") gives x_t = (1/n)(X_0 + 2 sum_k Re(X_k e^{i w_k t}) [+ X_ny (-1)^t]);
    # Var(2 Re(X_k e^{iw})) = 4 s_k^2 = 2 (s_re^2 + s_im^2), Var(X_0) = s_re^2.
    weights = torch.full((n_freq,), 2.0, dtype=torch.float64)
    weights[real_bins] = 1.0
    variance = float((weights[:, None] * scales**2).sum()) / horizon**2
    return scales.to(dtype=dtype, device=device), math.sqrt(variance)


def colored_standard_normal(
    streams: ProblemStreams,
    n_samples: int,
    horizon: int,
    action_dim: int,
    beta: float,
    dtype: torch.dtype,
) -> Tensor:
    """(P, n_samples, horizon, action_dim) noise, N(0, 1) per entry, PSD ~ 1/f**beta along horizon.

    Each (problem, sample, action dimension) sequence is independent.
    """
    if beta == 0.0:
        return streams.standard_normal((n_samples, horizon, action_dim), dtype)
    n_freq = horizon // 2 + 1
    # The FFT in float32 at least: CPU FFTs take no half precision (CUDA's only power-of-two sizes).
    work = torch.promote_types(dtype, torch.float32)
    scales, time_std = _spectral_scales(horizon, beta, work, streams.device)
    white = streams.standard_normal((n_samples, action_dim, n_freq, 2), work)
    spectrum = torch.view_as_complex(white.mul_(scales).contiguous())
    sequences = torch.fft.irfft(spectrum, n=horizon, dim=-1)  # (P, N, A, H)
    return (sequences / time_std).transpose(-1, -2).contiguous().to(dtype)
