"""STM keeps the warped image's amplitude spectrum and takes the source's phase (paper Eq. 6–7)."""
import numpy as np
import pytest
import torch

from monopcc.method.stm import structure_transplant


def _images(seed, shape=(2, 3, 16, 20)):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g), torch.rand(shape, generator=g)


def test_output_has_warped_amplitude_and_source_phase():
    warped, source = _images(0)
    out = structure_transplant(warped, source)
    assert out.shape == warped.shape and out.dtype == torch.float32 and not out.is_complex()
    spectrum_out, spectrum_warped, spectrum_source = (torch.fft.fft2(x.double()) for x in (out, warped, source))
    torch.testing.assert_close(spectrum_out.abs(), spectrum_warped.abs(), atol=1e-4, rtol=1e-4)
    meaningful = (spectrum_out.abs() > 1e-3) & (spectrum_source.abs() > 1e-3)
    assert meaningful.float().mean() > 0.99
    phase_difference = torch.angle(spectrum_out * spectrum_source.conj())[meaningful]
    assert phase_difference.abs().max() < 1e-3
    # Not trivially one of the inputs.
    assert (out - warped).abs().mean() > 0.05 and (out - source).abs().mean() > 0.05


def test_self_transplant_is_identity_and_source_brightness_does_not_matter():
    warped, source = _images(1)
    torch.testing.assert_close(structure_transplant(warped, warped), warped, atol=1e-5, rtol=0)
    reference = structure_transplant(warped, source)
    for k in (0.5, 0.8, 1.2, 3.0):
        torch.testing.assert_close(structure_transplant(warped, k * source), reference, atol=1e-5, rtol=0)


def test_brightness_follows_the_warped_image():
    warped, source = _images(2)
    torch.testing.assert_close(structure_transplant(1.3 * warped, source), 1.3 * structure_transplant(warped, source),
                               atol=1e-5, rtol=0)


def test_odd_sizes_round_trip():
    warped, source = _images(3, (1, 3, 15, 21))
    out = structure_transplant(warped, source)
    assert out.shape == (1, 3, 15, 21)
    torch.testing.assert_close(torch.fft.fft2(out.double()).abs(), torch.fft.fft2(warped.double()).abs(),
                               atol=1e-4, rtol=1e-4)


def test_differentiable():
    warped, source = (x.double().requires_grad_() for x in _images(4, (1, 2, 5, 6)))
    assert torch.autograd.gradcheck(structure_transplant, (warped, source), eps=1e-6, atol=1e-5)


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="must match"):
        structure_transplant(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 5))


def test_release_variant_matches_the_released_stm_with_its_batch_coupling(reference_dir):
    ref = {k: torch.from_numpy(v) for k, v in np.load(reference_dir / "ref_stm_release.npz").items()}
    mix = float(ref["amplitude_mix"])
    out = structure_transplant(ref["warped"], ref["source"], mix, all_axes=True, zero_out_of_range=True)
    torch.testing.assert_close(out, ref["output"], atol=1e-5, rtol=0)
    alone = structure_transplant(ref["warped"][:1], ref["source"][:1], mix, all_axes=True, zero_out_of_range=True)
    torch.testing.assert_close(alone, ref["output_first_image_alone"], atol=1e-5, rtol=0)
    assert (alone - out[:1]).abs().max() > 0.1  # the all-axes FFT couples the images of a batch
    per_image = structure_transplant(ref["warped"], ref["source"], mix, zero_out_of_range=True)
    torch.testing.assert_close(per_image[:1], structure_transplant(ref["warped"][:1], ref["source"][:1], mix,
                                                                   zero_out_of_range=True), atol=1e-6, rtol=0)


def test_amplitude_mix_of_zero_returns_the_source():
    source = torch.rand(2, 3, 16, 20)
    torch.testing.assert_close(structure_transplant(torch.rand(2, 3, 16, 20), source, 0.0), source,
                               atol=1e-5, rtol=0)
