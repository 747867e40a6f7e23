"""One vocabulary: the CLI's choices, the Blender UI's enums and the model registries name the same things."""

import argparse

import pytest

from ssnrb import vocabulary
from ssnrb.cli import build_parser
from ssnrb.errors import SsnrbError


def _choices(verb: str, option: str) -> tuple:
    parser = build_parser()
    verbs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    sub = verbs.choices[verb]
    if "." in option:  # a verb of a verb: "scene.new --template"
        sub_verb, option = option.split(".")
        sub = next(a for a in sub._actions if isinstance(a, argparse._SubParsersAction)).choices[sub_verb]
    return tuple(next(a for a in sub._actions if option in a.option_strings).choices)


def test_the_cli_offers_the_vocabulary():
    assert _choices("train", "--method") == vocabulary.GENERATOR_METHODS
    assert _choices("train", "--size") == vocabulary.TRAIN_SIZES == ("none",) + vocabulary.SIZES + ("auto",)
    assert _choices("train", "--architecture") == vocabulary.ARCHITECTURES
    assert _choices("train", "--base") == vocabulary.GENERATOR_BASES
    assert _choices("train-renderer", "--size") == vocabulary.SIZES
    assert _choices("train-renderer", "--rbuffer-source") == vocabulary.RBUFFER_SOURCES
    assert _choices("train-renderer", "--head") == vocabulary.RENDERER_HEADS
    assert _choices("export", "--preset") == tuple(vocabulary.PRESETS)
    assert _choices("scene", "new.--template") == vocabulary.SCENE_TEMPLATES


def test_the_model_registries_use_the_vocabulary():
    from ssnrb.ml.models import generator, renderer
    from ssnrb.ml.models.build import build_generator
    from ssnrb.ml.refraction import references

    assert generator.METHODS == vocabulary.GENERATOR_METHODS
    assert tuple(generator.SIZES) == vocabulary.SIZES
    assert set(generator.SSNRB_BASES) == set(vocabulary.GENERATOR_BASES)
    assert renderer.RENDERER_METHODS == vocabulary.RENDERER_METHODS
    assert renderer.DEFAULT_HEAD in vocabulary.RENDERER_HEADS
    assert references.REFERENCES == vocabulary.REFERENCE_METHODS
    for architecture in vocabulary.ARCHITECTURES:  # every name builds, and nothing else does
        config = generator.GeneratorConfig.for_size("uv", "xs", architecture=architecture)
        assert build_generator(config).config.architecture == architecture
    with pytest.raises(SsnrbError, match="architecture"):
        build_generator(generator.GeneratorConfig.for_size("uv", "xs", architecture="resnet"))


def test_the_blender_ui_offers_the_vocabulary():
    from ssnrb.ssnrb_addon import dataset_export, properties

    assert tuple(item[0] for item in properties.METHOD_ITEMS) == vocabulary.GENERATOR_METHODS
    assert tuple(item[0] for item in properties.SIZE_ITEMS) == vocabulary.TRAIN_SIZES
    assert tuple(item[0].lower() for item in properties.PRESET_ITEMS) == tuple(vocabulary.PRESETS)
    assert tuple(item[0] for item in properties.DEVICE_ITEMS) == vocabulary.DEVICES
    assert dataset_export.PRESETS is vocabulary.PRESETS
