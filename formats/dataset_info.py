"""`ssnrb info`: what a dataset holds, and whether every finished frame reads back."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import contract
from .frames import GLASS_AS_STORED, load_frame

NAMED_GLASS = 8  # more glass objects than this are summarised: their count, their IORs, the first few names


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
        "  glass: " + _glass_line(manifest["glass"])
        + f"; its layers stored {'as depth peels' if contract.glass_layout(manifest) == contract.GLASS_LAYOUT_PEELS else 'per object'}",
    ]
    coverage, valid = [], []
    for index in done:  # every file of the frame, as training reads it (the glass as stored: no layer per object)
        channels = load_frame(dataset, index, manifest, glass_as=GLASS_AS_STORED)
        layers = [values for name, values in channels.items()
                  if name.endswith(".coverage") and name != "opaque.coverage"]
        glass = (np.maximum.reduce(layers) if layers else np.zeros_like(channels["opaque.coverage"])) > 0.5
        coverage.append(glass.mean())
        valid.append(channels["target.valid"][glass].mean() if glass.any() else np.nan)
    if done:
        lines.append(f"  glass coverage {np.mean(coverage):.3f} of pixels, valid refraction {np.nanmean(valid):.3f} "
                     f"of glass pixels; all {len(done)} frames read back")
    return "\n".join(lines)


def _glass_line(glass: list[dict]) -> str:
    """Each glass object with its IOR; above NAMED_GLASS of them, their count, how many share each IOR and the
    first few names (a jewellery scene has dozens of gems)."""
    if len(glass) <= NAMED_GLASS:
        return ", ".join(f"{g['name']} (IOR {g['ior']:.3f})" for g in glass)
    iors: dict[str, int] = {}
    for g in glass:
        iors[f"{g['ior']:.3f}"] = iors.get(f"{g['ior']:.3f}", 0) + 1
    shares = ", ".join(f"{count} at IOR {ior}" for ior, count in sorted(iors.items()))
    names = ", ".join(g["name"] for g in glass[:4])
    return f"{len(glass)} objects ({shares}): {names} and {len(glass) - 4} more"
