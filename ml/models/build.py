"""One place that builds B from its config: the GlassNet layout or the CrystalNet-like peer."""

from __future__ import annotations

from ...errors import SsnrbError
from ...vocabulary import ARCHITECTURES
from .blocks import RBufferNetwork
from ...vocabulary import BASE_ONLY_SIZE
from .generator import BaseOnlyGenerator, GeneratorConfig, RBufferGenerator
from .peer import CrystalNetGenerator


def build_generator(config: GeneratorConfig) -> RBufferNetwork:
    """B of the config's architecture: RBufferGenerator, or the CrystalNet-like peer (ml/models/peer.py); size
    none is the base alone (BaseOnlyGenerator)."""
    if config.size == BASE_ONLY_SIZE:
        return BaseOnlyGenerator(config)
    if config.architecture == "crystalnet":
        return CrystalNetGenerator(config)
    if config.architecture != "glassnet":
        raise SsnrbError(f"unknown generator architecture {config.architecture!r}; choose one of "
                         f"{', '.join(ARCHITECTURES)}")
    return RBufferGenerator(config)
