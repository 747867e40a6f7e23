"""What a finished Bake shipped, for the panel: the gate's candidates with their val numbers, and the image
*SSNRB Bake Error* (the shipped candidate's albedo error on one val frame), read from the run folder
(RUN/shipped.json, RUN/bake_error.png: ml/train/gate.py writes them) without torch."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..formats import run_folder

ERROR_IMAGE_NAME = "SSNRB Bake Error"


def report_lines(run_dir) -> list[str]:
    """One line for the choice, one per candidate (albedo L1, R.L1 on val), one for the prior's failures."""
    try:
        record = run_folder.shipped_record(run_dir)
    except Exception as error:  # a damaged file is said, not raised into a panel's draw
        return [str(error)]
    if record is None:
        return []
    why = "lowest val albedo L1" if record.get("frames") else "no val frames to compare"
    lines = [f"Shipped: {record['shipped']} ({why})"]
    for candidate in record.get("candidates", []):
        mark = "*" if candidate["name"] == record["shipped"] else " "
        numbers = ", ".join(f"{label} {candidate[key]:.4f}" for key, label in (("albedo_l1", "albedo L1"),
                                                                              ("r_l1", "R.L1"))
                            if candidate.get(key) is not None)
        lines.append(f"{mark} {candidate['name']} ({candidate['size']}): {numbers}")
    if record.get("prior_failure_share") is not None:
        lines.append(f"the prior has no answer on {record['prior_failure_share']:.0%} of the val glass pixels")
    return lines


def load_error_image(run_dir) -> bpy.types.Image | None:
    """RUN/bake_error.png as the image SSNRB Bake Error (reloaded when it exists already), or None."""
    path = Path(run_dir) / run_folder.ERROR_IMAGE_NAME
    if not path.is_file():
        return None
    image = bpy.data.images.get(ERROR_IMAGE_NAME)
    if image is not None and Path(bpy.path.abspath(image.filepath)) == path:
        image.reload()
        return image
    if image is not None:
        bpy.data.images.remove(image)
    image = bpy.data.images.load(str(path), check_existing=False)
    image.name = ERROR_IMAGE_NAME
    return image
