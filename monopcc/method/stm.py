"""Structure transplant module (paper Eq. 6–7), and the variant of the authors' released trainer.

The intermediate image I_t→s carries the target's brightness but, warped with an imperfect depth,
loses structure. The Fourier phase holds the structure and the amplitude the brightness, so STM keeps
the amplitude of I_t→s and takes the phase of the real source I_s, per channel (the paper).

The released trainer differs in three settings, each a parameter here: the amplitude is a mix
0.5·|F(I_t→s)| + 0.5·|F(I_s)| (`amplitude_mix` 0.5), the FFT runs over all four axes (B, C, H, W), so
that each output image depends on the rest of its batch (`all_axes`), and every output value not
strictly inside (0, 1) is set to 0 (`zero_out_of_range`).
"""
import torch

_TINY = 1e-12


def structure_transplant(warped: torch.Tensor, source: torch.Tensor, amplitude_mix: float = 1.0,
                         all_axes: bool = False, zero_out_of_range: bool = False) -> torch.Tensor:
    """IFFT(A · FFT(source)/|FFT(source)|) with A = mix·|FFT(warped)| + (1 − mix)·|FFT(source)|: a real
    image (B,C,H,W) from two of that shape. Defaults: the paper (mix 1, per-image 2-D FFT).

    The real FFT suffices: both spectra are Hermitian, and so is their combination. Differentiable
    (except through the zeroing). A source frequency with zero amplitude has no phase; it contributes
    nothing. Half-precision inputs are computed in float32 (the FFT has no reduced-precision CPU kernels).
    """
    if warped.shape != source.shape:
        raise ValueError(f"warped {tuple(warped.shape)} and source {tuple(source.shape)} must match")
    if not 0.0 <= amplitude_mix <= 1.0:
        raise ValueError(f"amplitude_mix must be in [0, 1], got {amplitude_mix}")
    dtype = torch.promote_types(warped.dtype, torch.float32)
    dims = tuple(range(-warped.dim(), 0)) if all_axes else (-2, -1)
    spectrum_source = torch.fft.rfftn(source.to(dtype), dim=dims)
    amplitude_source = spectrum_source.abs()
    amplitude = torch.fft.rfftn(warped.to(dtype), dim=dims).abs()
    if amplitude_mix != 1.0:
        amplitude = amplitude_mix * amplitude + (1.0 - amplitude_mix) * amplitude_source
    phase = spectrum_source / amplitude_source.clamp_min(_TINY)
    out = torch.fft.irfftn(amplitude * phase, s=[warped.shape[d] for d in dims], dim=dims)
    if zero_out_of_range:
        out = torch.where((out > 0) & (out < 1), out, torch.zeros_like(out))
    return out
