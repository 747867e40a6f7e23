"""`ssnrb info`: what a dataset holds, and whether every finished frame reads back."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import contract
from .frames import read_gbuffer


def describe_dataset(dataset: str) -> str:
    manifest = contract.read_manifest(dataset)
    settings = manifest["settings"]
    done = contract.done_frames(manifest)
    lines = [
        f"dataset {Path(dataset).resolve()}",
        f"  scene {manifest['scene']['name']} (hash {manifest['scene']['content_hash']}), "
        f"Blender {manifest['blender_version']}",
        f"  {settings['resolution']}^2 px, screen texture x{settings['texture_scale']}, beauty "
        f"{str(settings['spp']) + ' spp' if settings['beauty'] else 'off'}, seed {settings['base_seed']}",
        f"  frames done {len(done)}/{settings['frames']} (train {len(contract.frames_of_split(manifest, 'train'))}, "
        f"val {len(contract.frames_of_split(manifest, 'val'))}, test {len(contract.frames_of_split(manifest, 'test'))})",
        "  glass: " + ", ".join(f"{g['name']} (IOR {g['ior']:.3f})" for g in manifest["glass"])
        + f"; its layers stored {'as depth peels' if contract.glass_layout(manifest) == contract.GLASS_LAYOUT_PEELS else 'per object'}",
    ]
    coverage, valid = [], []
    for index in done:
        channels = read_gbuffer(dataset, index, manifest)
        glass = np.maximum.reduce([channels[f"glass{g['slot']}.coverage"] for g in manifest["glass"]]) > 0.5
        coverage.append(glass.mean())
        valid.append(channels["target.valid"][glass].mean() if glass.any() else np.nan)
    if done:
        lines.append(f"  glass coverage {np.mean(coverage):.3f} of pixels, valid refraction {np.nanmean(valid):.3f} "
                     f"of glass pixels; all {len(done)} frames read back")
    return "\n".join(lines)
