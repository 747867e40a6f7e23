"""The Table-1 report's files: Markdown and CSV tables, and the figure of frames side by side."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..data.refraction_frames import RefractionFrames
from ..image.display import display

FIGURE_ORDER = ("glassnet", "uv", "screen", "ssnrb", "hybrid")

TABLE_COLUMNS = (("l1", "L1", "lower"), ("lpips", "LPIPS", "lower"), ("ssim", "SSIM", "higher"),
                 ("dists", "DISTS", "lower"), ("flip", "FLIP", "lower"), ("t_l1", "T.L1", "lower"),
                 ("t_ssim", "T.SSIM", "higher"), ("t_amp", "T.Amp", "lower"), ("r_l1", "R.L1", "lower"),
                 ("r_albedo_l1", "R.albedo", "lower"))


TIME_COLUMNS = (("ms_b", "B ms"), ("ms_lookup", "proj+lookup ms"), ("ms_r", "R ms"))


def _figure_positions(frames: RefractionFrames, count: int) -> list[int]:
    """The frames with the most glass in view (the figure's subjects)."""
    areas = [float(np.asarray(frames.arrays["glass_mask"][i]).sum()) for i in range(len(frames))]
    order = sorted(range(len(frames)), key=lambda i: -areas[i])
    return sorted(order[:max(1, count)])


def _format(value, digits: int = 5) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def markdown_table(report: dict) -> str:
    rows = report["rows"]
    header = ["Scene", "Method"] + [f"{title} {'↓' if better == 'lower' else '↑'}" for _, title, better in TABLE_COLUMNS]
    header += [title for _, title in TIME_COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    methods = [r for r in rows if r["method"] in FIGURE_ORDER]
    best = {}
    for name, _, better in TABLE_COLUMNS:
        values = [r["metrics"][name] for r in methods if r["metrics"].get(name) is not None]
        if len(values) > 1:
            best[name] = min(values) if better == "lower" else max(values)
    for row in rows:
        cells = [str(row["scene"]), row["label"]]
        for name, _, _ in TABLE_COLUMNS:
            value = row["metrics"].get(name)
            text = _format(value)
            if row["method"] in FIGURE_ORDER and value is not None and best.get(name) == value:
                text = f"**{text}**"
            cells.append(text)
        cells += [_format(row["timing_ms"][name], 2) for name, _ in TIME_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    notes = [f"Split: {report['split']} ({report['frames']} frames, {report['frames_with_glass']} with glass in view, "
             f"{report['resolution']}² px)" + (f"; {report['split_note']}" if report["split_note"] else "") + "."
             + (f" Images scored against {report['image_target']}." if report.get("image_target") else ""),
             f"Images compared as display images, {report['display_transform']}; T.* on the refractive area "
             f"(glass coverage > 0.5); R.L1 on valid glass pixels against the method's own lookup of the "
             f"ray-traced target (screen texture for ssnrb/screen, object texture for uv), R.albedo against the "
             f"traced refracted albedo (one reference for all). Best learned method per column in bold.",
             f"Stage times: ms/frame at batch 1 on {report['device']} ({report['torch_threads']} threads), "
             f"median of {report['timing']['repeats']} warm runs under torch.inference_mode."]
    missing = {}
    for row in rows:
        for name, why in row["why_missing"].items():
            missing.setdefault((name, why), []).append(row["label"])
    for (name, why), labels in missing.items():
        title = dict((n, t) for n, t, _ in TABLE_COLUMNS)[name]
        notes.append(f"{title} n/a for {', '.join(labels)}: {why}.")
    for row in rows:
        for note in row["notes"]:
            notes.append(f"{row['label']}: {note}.")
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {note}" for note in notes) + "\n"


def _csv(report: dict) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["scene", "method", "label", "run", "metric", "value"])
    for row in report["rows"]:
        for name, _, _ in TABLE_COLUMNS:
            value = row["metrics"].get(name)
            writer.writerow([row["scene"], row["method"], row["label"], row["run"], name,
                             "" if value is None else repr(value)])
        for name, _ in TIME_COLUMNS:
            value = row["timing_ms"][name]
            writer.writerow([row["scene"], row["method"], row["label"], row["run"], name,
                             "" if value is None else repr(value)])
    return buffer.getvalue()


def _crop_box(mask: np.ndarray, margin: int = 3) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(mask > 0.5)
    height, width = mask.shape
    if len(rows) == 0:
        return 0, height, 0, width
    top, bottom = max(0, rows.min() - margin), min(height, rows.max() + 1 + margin)
    left, right = max(0, cols.min() - margin), min(width, cols.max() + 1 + margin)
    side = max(bottom - top, right - left)  # square crops
    top, left = max(0, min(top, height - side)), max(0, min(left, width - side))
    return top, min(height, top + side), left, min(width, left + side)


def _figure(path: Path, data: dict, rows: list, frames, positions: list[int]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    shown = [row for method in FIGURE_ORDER for row in rows if row.method == method and not row.reference
             and row.renderer is not None]
    columns = ["_truth"] + [row.label for row in shown]
    titles = ["ground truth"] + [row.label for row in shown]
    positions = [p for p in positions if p in data] or positions[:1]
    line_titles = ("image", "glass crop", "R-buffer (crop)", "|error| (crop)")
    fig, axes = plt.subplots(len(line_titles) * len(positions), len(columns),
                             figsize=(2.2 * len(columns), 2.2 * len(line_titles) * len(positions)), squeeze=False)
    error_max = 0.25
    for block, position in enumerate(positions):
        entries = data.get(position, {})
        truth = entries.get("_truth")
        top, bottom, left, right = _crop_box(truth["mask"]) if truth else (0, 1, 0, 1)
        for column, key in enumerate(columns):
            entry = entries.get(key)
            for line in range(len(line_titles)):
                axis = axes[block * len(line_titles) + line, column]
                axis.set_xticks([])
                axis.set_yticks([])
                if block == 0 and line == 0:
                    axis.set_title(titles[column], fontsize=8)
                if column == 0:
                    axis.set_ylabel(f"frame {frames.frame_indices[position]}\n{line_titles[line]}", fontsize=7)
                if entry is None or truth is None:
                    axis.axis("off") if column else None
                    continue
                image = np.clip(entry["image"].transpose(1, 2, 0), 0, 1)
                if line == 0:
                    axis.imshow(image, interpolation="nearest")
                    axis.add_patch(Rectangle((left - 0.5, top - 0.5), right - left, bottom - top, fill=False,
                                             edgecolor="yellow", linewidth=0.8))
                elif line == 1:
                    axis.imshow(image[top:bottom, left:right], interpolation="nearest")
                elif line == 2:
                    if entry["rbuffer"] is None:
                        axis.text(0.5, 0.5, "no R-buffer", ha="center", va="center", fontsize=7,
                                  transform=axis.transAxes)
                    else:
                        rbuffer = np.clip(display(entry["rbuffer"]).transpose(1, 2, 0), 0, 1)
                        axis.imshow(rbuffer[top:bottom, left:right], interpolation="nearest")
                else:
                    if key == "_truth":
                        axis.imshow(truth["mask"][top:bottom, left:right], cmap="gray", vmin=0, vmax=1,
                                    interpolation="nearest")
                        axis.set_xlabel("glass mask", fontsize=7)
                        continue
                    truth_image = truth["image"].transpose(1, 2, 0)
                    error = np.abs(entry["image"].transpose(1, 2, 0) - truth_image).mean(axis=-1)
                    axis.imshow(error[top:bottom, left:right], cmap="magma", vmin=0, vmax=error_max,
                                interpolation="nearest")
                    axis.set_xlabel(f"mean {error[top:bottom, left:right].mean():.3f} (scale 0-{error_max})",
                                    fontsize=6)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


