"""Image metrics: identities, orderings under known perturbations, masks, scikit-image agreement, FLIP guards.

Measured: our SSIM and skimage's structural_similarity differ by < 1e-12 on these images
(the bound asserted is the issue's 1e-3).
"""

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from ssnrb.ml.eval import image_metrics as im
from ssnrb.ml.eval import perceptual
from ssnrb.ml.image import display as tone
from ssnrb.ml.image.arrays import as_batch
from ssnrb.ml.image.ssim import ssim_map
from ssnrb.ml.eval.image_metrics import ImageMetricError


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _texture(height=48, width=40, seed=0):
    """A smooth image with edges and some fine detail, values in [0, 1]."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    image = np.stack([0.5 + 0.4 * np.sin(9 * x + 3 * y), 0.5 + 0.3 * np.cos(7 * y), (x > 0.5) * 0.6 + 0.2], -1)
    return np.clip(image + 0.05 * rng.standard_normal(image.shape), 0, 1)


def _noisy(image, sigma, seed=1):
    return np.clip(image + sigma * np.random.default_rng(seed).standard_normal(image.shape), 0, 1)


def _mask(height=48, width=40):
    mask = np.zeros((height, width))
    mask[10:30, 8:26] = 1.0
    return mask


def test_identical_images_score_perfectly():
    a = _texture()
    mask = _mask()
    assert im.l1(a, a) == 0.0 and im.ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert im.masked_l1(a, a, mask) == 0.0 and im.masked_ssim(a, a, mask) == pytest.approx(1.0, abs=1e-12)
    assert im.amplitude_spectrum_l2(a, a, mask) == 0.0
    assert im.flip(a, a) == 0.0
    hdr = torch.from_numpy(a.transpose(2, 0, 1) * 4.0)
    values = im.frame_metrics(hdr, hdr, torch.from_numpy(mask)[None])
    assert values["l1"] == 0 and values["flip"] == 0 and values["t_amp"] == 0
    assert values["ssim"] == pytest.approx(1.0) and values["t_ssim"] == pytest.approx(1.0)


def test_more_noise_is_worse_on_every_metric():
    a, mask = _texture(), _mask()
    scores = [(im.l1(a, b), im.ssim(a, b), im.flip(a, b), im.masked_l1(a, b, mask), im.masked_ssim(a, b, mask),
               im.amplitude_spectrum_l2(a, b, mask)) for b in (_noisy(a, s) for s in (0.02, 0.06, 0.15))]
    for better, worse in zip(scores, scores[1:]):
        l1, ssim, flip, t_l1, t_ssim, t_amp = zip(better, worse)
        assert l1[0] < l1[1] and flip[0] < flip[1] and t_l1[0] < t_l1[1] and t_amp[0] < t_amp[1]
        assert ssim[0] > ssim[1] and t_ssim[0] > t_ssim[1]
    blurred = (a + np.roll(a, 1, 0) + np.roll(a, 1, 1) + np.roll(a, (1, 1), (0, 1))) / 4
    assert im.ssim(a, blurred) < 1.0 and im.amplitude_spectrum_l2(a, blurred, mask) > 0


def test_masked_metrics_ignore_pixels_outside_the_mask():
    a, mask = _texture(), _mask()
    b = _noisy(a, 0.05)
    outside = mask[..., None] < 0.5
    rng = np.random.default_rng(5)
    a2 = np.where(outside, rng.random(a.shape), a)
    b2 = np.where(outside, rng.random(a.shape), b)
    for metric in (im.masked_l1, im.masked_ssim, im.amplitude_spectrum_l2):
        assert metric(a2, b2, mask) == pytest.approx(metric(a, b, mask), abs=1e-12), metric.__name__
    assert im.masked_l1(a, b, np.zeros_like(mask)) is None and im.masked_ssim(a, b, np.zeros_like(mask)) is None
    # inside the mask they do look, and a full mask is the plain (uncropped) SSIM map's mean
    assert im.masked_l1(a, a2, mask) == 0.0 and im.masked_l1(a, a2, 1 - mask) > 0
    full = np.ones_like(mask)
    ta, tb = as_batch(a), as_batch(b)
    assert im.masked_ssim(a, b, full) == pytest.approx(float(ssim_map(ta, tb).mean()), abs=1e-12)


def test_t_amp_is_bounded_by_the_masked_rms_error():
    a, mask = _texture(), _mask()
    b = _noisy(a, 0.1)
    rms = np.sqrt((((a - b) * mask[..., None]) ** 2).sum() / (mask.sum() * 3))
    assert 0 < im.amplitude_spectrum_l2(a, b, mask) <= rms + 1e-12


@pytest.mark.parametrize("shape,sigma,data_range", [((48, 40, 3), 0.05, 1.0), ((64, 64, 3), 0.2, 1.0),
                                                    ((23, 31, 3), 0.1, 1.0), ((32, 32, 3), 0.1, 2.0)])
def test_ssim_agrees_with_scikit_image(shape, sigma, data_range):
    a = _texture(*shape[:2], seed=3) * data_range
    b = _noisy(a, sigma * data_range, seed=4)
    ours = im.ssim(a, b, data_range=data_range)
    theirs = structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                   data_range=data_range, channel_axis=-1)
    assert abs(ours - theirs) < 1e-3, (ours, theirs)
    assert abs(ours - theirs) < 1e-9  # in fact it is the same computation


def _brute_force_masked_ssim(a, b, mask, data_range=1.0, sigma=1.5, truncate=3.5):
    """T.SSIM written out pixel by pixel: an (2r+1)^2 Gaussian window, weights kept on masked pixels only.

    Window positions past the border are mirrored half-sample (d c b a | a b c d), as scipy's
    'reflect'; at each masked pixel and channel the weighted means, variances and covariance use
    the window's masked pixels with their weights renormalised to sum 1; T.SSIM is the mean of
    SSIM over the masked pixels and the channels.
    """
    radius = int(truncate * sigma + 0.5)
    offsets = np.arange(-radius, radius + 1)
    taps = np.exp(-0.5 * (offsets / sigma) ** 2)
    taps /= taps.sum()
    height, width, channels = a.shape

    def mirrored(index, length):
        index = index % (2 * length)
        return np.where(index < length, index, 2 * length - 1 - index)

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    values = []
    for y, x in zip(*np.nonzero(mask)):
        rows, columns = mirrored(y + offsets, height)[:, None], mirrored(x + offsets, width)[None, :]
        weights = np.outer(taps, taps) * mask[rows, columns]
        weights = weights / weights.sum()
        for c in range(channels):
            wa, wb = a[rows, columns, c], b[rows, columns, c]
            mean_a, mean_b = (weights * wa).sum(), (weights * wb).sum()
            var_a = (weights * (wa - mean_a) ** 2).sum()
            var_b = (weights * (wb - mean_b) ** 2).sum()
            cov = (weights * (wa - mean_a) * (wb - mean_b)).sum()
            values.append((2 * mean_a * mean_b + c1) * (2 * cov + c2)
                          / ((mean_a ** 2 + mean_b ** 2 + c1) * (var_a + var_b + c2)))
    return float(np.mean(values))


def test_masked_ssim_equals_a_brute_force_window_on_a_partial_mask():
    a = _texture(13, 12, seed=6)
    b = _noisy(a, 0.1, seed=7)
    mask = np.random.default_rng(8).random((13, 12)) < 0.6
    mask[4:8, 3:7] = False  # a hole: windows around it keep only their masked pixels
    mask[0, :] = True  # masked pixels on the border: their windows are mirrored
    ours, reference = im.masked_ssim(a, b, mask), _brute_force_masked_ssim(a, b, mask)
    print(f"T.SSIM {ours:.12f}, brute force {reference:.12f}")
    assert 0.3 < reference < 0.95  # neither trivial nor perfect
    assert abs(ours - reference) < 1e-9


def test_masked_ssim_with_a_full_mask_is_scikit_image_uncropped_map_mean():
    a = _texture(23, 31, seed=9)
    b = _noisy(a, 0.1, seed=10)
    _, full_map = structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                        data_range=1.0, channel_axis=-1, full=True)
    ours = im.masked_ssim(a, b, np.ones(a.shape[:2]))
    assert abs(ours - float(full_map.mean())) < 1e-9, (ours, float(full_map.mean()))


def test_flip_refuses_bad_input_with_our_error_instead_of_exiting():
    a = _texture().astype(np.float32)
    bad = a.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(ImageMetricError, match="NaN"):
        im.flip(a, bad)
    with pytest.raises(ImageMetricError, match="shape"):
        im.flip(a, a[:-1])
    with pytest.raises(ImageMetricError, match="HxWx3"):
        im.flip(a[..., :2], a[..., :2])
    with pytest.raises(ImageMetricError, match=r"\[0, 1\]"):
        im.flip(a, a - 0.5)
    with pytest.raises(ImageMetricError, match="floating"):
        im.flip((a * 255).astype(np.uint8), (a * 255).astype(np.uint8))
    with pytest.raises(ImageMetricError, match="NaN"):
        im.frame_metrics(torch.full((3, 16, 16), float("nan")), torch.zeros(3, 16, 16), torch.ones(1, 16, 16))
    assert im.flip(a, a) == 0.0  # and the process is still here


def test_display_transform_round_trips_and_stays_in_range():
    x = torch.tensor([0.0, 1e-4, 0.02, 0.5, 1.0, 4.0, 100.0], dtype=torch.float64)
    shown = tone.display(x)
    assert float(shown.min()) >= 0 and float(shown.max()) < 1 and bool((shown[1:] > shown[:-1]).all())
    assert torch.allclose(tone.display_inverse(shown), x, rtol=1e-6, atol=1e-9)
    assert np.allclose(tone.display(x.numpy()), shown.numpy())


def test_perceptual_metrics_without_weights_say_where_they_looked(monkeypatch, tmp_path):
    for variable in list(perceptual.WEIGHT_ENV.values()) + [perceptual.WEIGHT_DIR_ENV]:
        monkeypatch.delenv(variable, raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty_torch_home"))
    metrics = perceptual.PerceptualMetrics()
    a = torch.rand(3, 32, 32)
    assert metrics("lpips", a, a) is None and metrics("dists", a, a) is None
    for name in ("lpips", "dists"):
        assert metrics.status[name].startswith("n/a") and str(tmp_path / "empty_torch_home") in metrics.status[name]
        assert "nothing is downloaded" in metrics.status[name]


def test_perceptual_metrics_load_weights_from_disk(monkeypatch, tmp_path):
    """Randomly initialised networks in the torchvision / lpips / DISTS layouts, found via the env folder."""
    from safetensors.torch import save_file

    torch.manual_seed(0)
    lpips, dists = perceptual.LPIPS(), perceptual.DISTS()
    for lin in lpips.lins:
        lin.weight.data.abs_()  # LPIPS's learned weights are non-negative
    save_file({f"features.{k}": v.contiguous() for k, v in lpips.features.state_dict().items()},
              str(tmp_path / "alexnet.safetensors"))
    save_file({f"lin{i}.model.1.weight": lin.weight.data.contiguous() for i, lin in enumerate(lpips.lins)},
              str(tmp_path / "lpips_alex.safetensors"))
    torch.save({f"features.{k}": v for k, v in dists.features.state_dict().items()}, str(tmp_path / "vgg16.pth"))
    save_file({"alpha": torch.rand(1, 1475, 1, 1), "beta": torch.rand(1, 1475, 1, 1)}, str(tmp_path / "dists.safetensors"))
    monkeypatch.setenv(perceptual.WEIGHT_DIR_ENV, str(tmp_path))
    metrics = perceptual.PerceptualMetrics()
    assert metrics.models["lpips"] is not None and metrics.models["dists"] is not None, metrics.status
    a = torch.from_numpy(_texture(64, 64).transpose(2, 0, 1)).float()
    b = torch.from_numpy(_noisy(_texture(64, 64), 0.2).transpose(2, 0, 1)).float()
    for name in ("lpips", "dists"):
        assert metrics(name, a, a) == pytest.approx(0.0, abs=1e-5)
        assert metrics(name, a, b) > 1e-4
