"""The neural renderer R: shapes, order invariance, checkpoints of kind 'renderer', and a short training.

Measured (2 contended CPU cores, 1 torch thread): a 150-step xs run at 16x16 takes ~2-4 s.
"""

import json
from pathlib import Path

import pytest
import torch

from synthetic_dataset import write_synthetic_dataset
from ssnrb.cli import main
from ssnrb.errors import SsnrbError
from ssnrb.formats import contract
from ssnrb.ml.models.checkpoint import list_checkpoints, load_checkpoint, load_generator, load_renderer, save_checkpoint
from ssnrb.ml.image.display import display
from ssnrb.ml.refraction.references import reference_rbuffer
from ssnrb.ml.models.renderer import (NeuralRenderer, RendererConfig, renderer_arguments, renderer_display_at,
    renderer_loss)
from ssnrb.formats.run_folder import read_log
from ssnrb.ml.train.train_generator import train
from ssnrb.ml.data.renderer_frames import RendererFrames
from ssnrb.ml.models.inference import rbuffer_textures
from ssnrb.ml.train.train_renderer import train_renderer

SETTINGS = dict(size="xs", device="cpu", batch_size=4, lr=3e-3, log_every=1, progress=False)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("renderer") / "dataset"
    write_synthetic_dataset(folder, frames=20, resolution=16, texture_scale=2)
    return folder


@pytest.fixture(scope="module")
def generator_run(small_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "b_ssnrb"
    train(small_dataset, method="ssnrb", steps=60, out_dir=run, val_every=60, checkpoint_every=60, **SETTINGS)
    return run


def _inputs(batch=2, layers=2, size=16):
    torch.manual_seed(1)
    glass = torch.rand(batch, layers, 17, size, size)
    glass[:, :, 14] = (glass[:, :, 14] > 0.5).float()  # coverage channel
    return torch.randn(batch, 14, size, size), glass, (glass[:, :, 14].amax(1, keepdim=True) > 0.5).float()


@pytest.mark.parametrize("method", ["ssnrb", "screen", "uv", "glassnet"])
def test_output_is_finite_linear_hdr_and_glass_order_does_not_matter(method):
    model = NeuralRenderer(RendererConfig.for_size(method, "xs")).eval()
    opaque, glass, mask = _inputs()
    rbuffer = torch.rand(2, 3, 16, 16) if method != "glassnet" else None
    albedo = torch.rand(2, 3, 16, 16)
    with torch.no_grad():
        image = model(opaque, glass, mask, rbuffer, albedo=albedo)
        swapped = model(opaque, glass.flip(1), mask, rbuffer, albedo=albedo)
        shown = model.display_image(opaque, glass, mask, rbuffer, albedo=albedo)
    assert image.shape == (2, 3, 16, 16) and bool(torch.isfinite(image).all()) and float(image.min()) >= 0
    assert torch.allclose(image, swapped, atol=1e-5)
    assert torch.allclose(display(image), shown, atol=1e-4)
    assert model.config.rbuffer_channels == (0 if method == "glassnet" else 3)


@pytest.mark.parametrize("method", ["ssnrb", "glassnet"])
def test_factored_head_multiplies_in_the_textures_it_receives(method):
    """With its last layer zeroed the factored head is base * 1 + 0.01: the filtered albedo outside the glass, the
    R-buffer texture inside it (glassnet: nothing inside), each pixel's detail passed through untouched."""
    model = NeuralRenderer(RendererConfig.for_size(method, "xs")).eval()
    assert model.config.head == "factored"
    with torch.no_grad():
        model.head[-1].weight.zero_()
    opaque, glass, mask = _inputs()
    albedo = torch.rand(2, 3, 16, 16)
    rbuffer = torch.rand(2, 3, 16, 16) if method != "glassnet" else None
    with torch.no_grad():
        shown = model.display_image(opaque, glass, mask, rbuffer, albedo=albedo)
    with pytest.raises(SsnrbError, match="pass albedo"):
        model.display_image(opaque, glass, mask, rbuffer)
    base = albedo * (1 - mask) + (rbuffer * mask if rbuffer is not None else 0)
    assert torch.allclose(shown, display(base + 0.01), atol=1e-5)
    assert float(mask.mean()) > 0.2 and float((1 - mask).mean()) > 0.2  # both regions are tested


def test_shading_at_a_lower_resolution_keeps_the_full_resolution_textures():
    """renderer_display_at upsamples only the shading: with a constant shading (last layer's weights zeroed) every
    factor gives the full-resolution image exactly, texture detail included; a trained-like shading changes little."""
    model = NeuralRenderer(RendererConfig.for_size("ssnrb", "xs")).eval()
    opaque, glass, mask = _inputs(batch=1)
    batch = {"opaque": opaque, "glass": glass, "glass_mask": mask, "screen": torch.rand(1, 3, 64, 64)}
    rbuffer = torch.rand(1, 3, 16, 16)
    with torch.no_grad():
        varied = [renderer_display_at(model, batch, rbuffer, factor) for factor in (1, 2, 4)]
        model.head[-1].weight.zero_()
        constant = [renderer_display_at(model, batch, rbuffer, factor) for factor in (1, 2, 4)]
        full = model.display_image(**renderer_arguments(model.config, batch, rbuffer))
    assert torch.equal(constant[0], full)
    assert all(float((image - full).abs().max()) < 1e-6 for image in constant[1:])
    assert 0 < float((varied[1] - varied[0]).abs().mean()) < 0.05
    direct = NeuralRenderer(RendererConfig.for_size("ssnrb", "xs", head="direct"))
    with pytest.raises(SsnrbError, match="needs the factored renderer"):
        renderer_display_at(direct, batch, rbuffer, 2)


def test_renderer_head_defaults_and_configs_saved_before_it():
    saved = RendererConfig.for_size("ssnrb", "xs").as_dict()
    saved.pop("head")  # a run written before the head existed is the direct head it was
    assert RendererConfig(**saved).head == "direct"
    direct = NeuralRenderer(RendererConfig(**saved))
    assert direct.head[-1].out_channels == 3
    assert NeuralRenderer(RendererConfig.for_size("ssnrb", "xs")).head[-1].out_channels == 6
    with pytest.raises(SsnrbError, match="unknown renderer head 'sharp'"):
        NeuralRenderer(RendererConfig.for_size("ssnrb", "xs", head="sharp"))


def test_rbuffer_and_direct_inputs_are_required_where_configured():
    opaque, glass, mask = _inputs()
    with pytest.raises(SsnrbError, match="needs the R-buffer"):
        NeuralRenderer(RendererConfig.for_size("ssnrb", "xs"))(opaque, glass, mask)
    lit = NeuralRenderer(RendererConfig.for_size("glassnet", "xs", use_direct=True))
    with pytest.raises(SsnrbError, match="direct lighting"):
        lit(opaque, glass, mask)
    assert lit(opaque, glass, mask, direct=torch.rand(2, 3, 16, 16), albedo=torch.rand(2, 3, 16, 16)).shape == \
        (2, 3, 16, 16)
    assert RendererConfig.for_size("ssnrb", "s").use_direct is False  # EEVEE's direct light is not Cycles'
    with pytest.raises(SsnrbError, match="unknown renderer method"):
        RendererConfig.for_size("eevee", "xs")


def test_loss_is_zero_for_the_target_and_grows_with_error():
    beauty = torch.rand(2, 3, 16, 16) * 3
    perfect, parts = renderer_loss(display(beauty), beauty)
    assert float(perfect) == pytest.approx(0.0, abs=1e-5) and parts["dssim"] == pytest.approx(0.0, abs=1e-5)
    worse, _ = renderer_loss((display(beauty) + 0.1 * torch.randn_like(beauty)).clamp(0, 1), beauty)
    assert float(worse) > 0.05


def test_renderer_checkpoints_have_their_own_kind(tmp_path):
    model = NeuralRenderer(RendererConfig.for_size("uv", "xs", generator={"run": "b", "checkpoint": "b.json"}))
    run_config = {"dataset": {"schema_version": contract.SCHEMA_VERSION, "content_hash": "h"}}
    path = save_checkpoint(tmp_path / "r", model, None, 3, run_config)
    assert json.loads(path.read_text())["kind"] == "renderer"
    loaded = load_renderer(tmp_path / "r")
    assert loaded.config == model.config
    for name, tensor in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor)
    with pytest.raises(SsnrbError, match="a renderer checkpoint, not a generator"):
        load_generator(tmp_path / "r")
    assert load_checkpoint(path, kind=None)[1]["kind"] == "renderer"


def test_truth_rbuffer_is_the_oracle_lookup_and_predicted_comes_from_b(small_dataset, generator_run):
    frames = RendererFrames(small_dataset, "val")
    truth = rbuffer_textures("ssnrb", "truth", frames)
    batch = frames.batch(list(range(len(frames))))
    valid = (batch["glass_mask"] > 0.5) & (batch["target_valid"] > 0.5)
    assert torch.allclose(truth, reference_rbuffer("ssnrb", batch) * valid)
    generator = load_generator(generator_run)
    predicted = rbuffer_textures("ssnrb", "predicted", frames, generator)
    assert predicted.shape == truth.shape and not torch.equal(predicted, truth)
    assert float(predicted[(batch["glass_mask"] < 0.5).expand_as(predicted)].abs().max()) == 0.0
    assert rbuffer_textures("glassnet", "truth", frames) is None
    with pytest.raises(SsnrbError, match="needs a trained generator"):
        rbuffer_textures("ssnrb", "predicted", frames)


def test_training_lowers_the_loss_names_its_b_and_resumes_the_same_curve(small_dataset, generator_run, tmp_path):
    run = tmp_path / "r"
    summary = train_renderer(small_dataset, generator=generator_run, rbuffer_source="truth", steps=150, out_dir=run,
                             val_every=75, checkpoint_every=75, **SETTINGS)
    log = read_log(run)
    losses = {e["step"]: e["loss"] for e in log if e["split"] == "train"}
    first, last = sum(losses[s] for s in range(1, 11)) / 10, sum(losses[s] for s in range(141, 151)) / 10
    assert last < 0.75 * first, (first, last)
    val = [e for e in log if e["split"] == "val"]
    assert [e["step"] for e in val] == [75, 150] and {"l1", "ssim", "t_l1", "truth_l1"} <= set(val[-1])
    config = json.loads(list_checkpoints(run)[-1].read_text())
    assert config["kind"] == "renderer" and config["method"] == "ssnrb" and config["size"] == "xs"
    assert config["model"]["rbuffer_source"] == "truth"
    assert config["model"]["generator"]["run"] == str(generator_run) and config["model"]["generator"]["step"] == 60
    assert summary["val"]["l1"] == val[-1]["l1"]

    resumed = tmp_path / "resumed"
    resumed.mkdir()
    for path in run.glob("step_0000075*"):
        (resumed / path.name).write_bytes(path.read_bytes())
    train_renderer(small_dataset, out_dir=resumed, resume=True, **{**SETTINGS, "log_every": 1})
    again = {e["step"]: e["loss"] for e in read_log(resumed) if e["split"] == "train"}
    assert max(abs(again[s] - losses[s]) for s in range(76, 151)) <= 1e-5


def test_a_run_given_its_b_by_a_relative_path_resumes_from_another_folder(small_dataset, generator_run, tmp_path,
                                                                         monkeypatch):
    """R's config names its B by an absolute path, so ``train-renderer --resume`` (a bench, a Bake) finds B whatever
    the folder it is started from."""
    monkeypatch.chdir(generator_run.parent)
    run = tmp_path / "relative"
    train_renderer(small_dataset, generator=generator_run.name, rbuffer_source="truth", steps=2, out_dir=run,
                   **SETTINGS)
    recorded = json.loads(list_checkpoints(run)[-1].read_text())["model"]["generator"]
    assert Path(recorded["checkpoint"]).is_absolute() and Path(recorded["run"]) == generator_run.resolve()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    train_renderer(small_dataset, steps=4, out_dir=run, resume=True, **SETTINGS)
    assert json.loads(list_checkpoints(run)[-1].read_text())["step"] == 4


def test_glassnet_needs_no_generator_and_the_cli_verb_runs(small_dataset, tmp_path, capsys):
    code = main(["train-renderer", str(small_dataset), "--size", "xs", "--steps", "3", "--out", str(tmp_path / "g"),
                 "--device", "cpu", "--batch-size", "2"])
    assert code == 0 and "trained renderer glassnet/xs (R-buffer: none" in capsys.readouterr().out
    assert load_renderer(tmp_path / "g").config.method == "glassnet"
    assert load_renderer(tmp_path / "g").config.use_direct is True  # the exported direct-light pass, by default
    assert main(["train-renderer", str(small_dataset), "--size", "xs", "--steps", "3", "--out", str(tmp_path / "d"),
                 "--device", "cpu", "--batch-size", "2", "--no-direct"]) == 0
    assert load_renderer(tmp_path / "d").config.use_direct is False
    no_beauty = tmp_path / "no_beauty"
    write_synthetic_dataset(no_beauty, frames=10, resolution=16, texture_scale=2, beauty=False)
    with pytest.raises(SsnrbError, match="without --no-beauty"):
        train_renderer(no_beauty, steps=2, out_dir=tmp_path / "x", **SETTINGS)
    with pytest.raises(SsnrbError, match="R-buffer source"):
        train_renderer(small_dataset, rbuffer_source="guess", steps=2, out_dir=tmp_path / "y", **SETTINGS)
