"""Numbers of the `analytic` refraction prior: accuracy on the built-in scenes, speed.

    PYTHONPATH=... python -m ssnrb.bench.analytic_numbers [--work bench/work] [--out bench/results]

Accuracy: ``ssnrb score`` (ml/eval/score.py) of analytic, identity and oracle on the test split
of the bunny, buddha and hemisphere draft datasets (64x64, exported by bench/workspace.py
like the other benches). Speed: analytic + W2S + lookup on one bunny frame (batch 1,
torch.inference_mode, median of warm repeats) at 64, 128 and 256 pixels, with 1 and 2 torch
threads, and where the time goes (cProfile, 1 thread). Writes analytic.json and analytic.md.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
from pathlib import Path

from ..ml.eval.timing import median_ms as timed_median_ms

SCENES = ("bunny", "buddha", "hemisphere")
TARGET_RATIO = {"bunny": 1.15, "buddha": 1.5, "hemisphere": 1.5}  # the analytic / oracle albedo L1 ratio the prior is to stay under
SPEED_RESOLUTIONS = (64, 128, 256)
SPEED_FRAMES = 10  # frames exported at 128 and 256 for the timing (no beauty)
REPEATS = 15
DOME_OUTER_RADIUS, DOME_THICKNESS = 1.7, 0.08  # the hemisphere template's shell (ssnrb_addon/scenes/builtin.py)


def _hemisphere_split(dataset):
    """Albedo L1 of analytic and oracle where the traced target lies inside the dome and where
    beyond its far wall: the far wall is in no buffer (one front and one back surface per
    layer), so the second group shows what that costs. The dome's centre is fitted per frame
    from its front layer (position - outer radius * normal)."""

    from ..formats.frames import GLASS_INPUT_LAYOUT, layout_slice
    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.data.refraction_frames import supervised_mask
    from ..ml.eval.rbuffer_metrics import mean_abs
    from ..ml.refraction.references import reference_result

    frames = RefractionFrames(dataset, "test", cache=False)
    batch = frames.batch(range(len(frames)))
    slot = [g["name"] for g in frames.manifest["glass"]].index("Dome")
    glass = batch["glass"][:, slot]
    covered = glass[:, layout_slice(GLASS_INPUT_LAYOUT, "coverage")] > 0.5
    front = frames.bounds.denormalise(glass[:, layout_slice(GLASS_INPUT_LAYOUT, "front.position")])
    normal = glass[:, layout_slice(GLASS_INPUT_LAYOUT, "front.normal")]
    centre = ((front - DOME_OUTER_RADIUS * normal) * covered).sum((2, 3)) / covered.sum((2, 3)).clamp(min=1)
    inside = (batch["target_position"] - centre[:, :, None, None]).norm(dim=1, keepdim=True) < \
        DOME_OUTER_RADIUS - DOME_THICKNESS
    mask = supervised_mask(batch)
    errors = {name: mean_abs(reference_result(name, batch, frames.bounds)["rbuffer_texture"], batch["target_albedo"])
              for name in ("analytic", "oracle")}
    split = {}
    for label, where in (("target inside the dome", mask & inside), ("target beyond the far wall", mask & ~inside)):
        split[label] = {"share": float(where.sum() / mask.sum()),
                        **{name: float((error * where).sum() / where.sum()) for name, error in errors.items()}}
    return split


def _datasets(work):
    drafts = {scene: work.dataset(work.scene(scene), f"{scene}_draft", "draft") for scene in SCENES}
    bunny = work.scene("bunny")
    speed = {64: drafts["bunny"]}
    for resolution in SPEED_RESOLUTIONS[1:]:
        speed[resolution] = work.dataset(bunny, f"bunny_res{resolution}", "draft", res=resolution,
                                         frames=SPEED_FRAMES, no_beauty=True)
    return drafts, speed


def _timing(dataset, threads_list):
    import torch

    from ..ml.refraction.analytic import analytic_refraction
    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.refraction.projection import lookup, project_to_ndc

    frames = RefractionFrames(dataset, "train", cache=False)
    areas = [float(frames.arrays["glass_mask"][i].sum()) for i in range(len(frames))]
    position = sorted(range(len(frames)), key=lambda i: areas[i])[len(frames) // 2]  # median glass area
    batch = frames.batch([position])

    def prior():
        return analytic_refraction(batch, frames.bounds)

    result = prior()

    def projection_lookup():
        return lookup(batch["screen"], project_to_ndc(result["position"], batch["V"], batch["P"])[0])

    def median_ms(function):
        return timed_median_ms(function, REPEATS)

    out = {"frame": frames.frame_indices[position], "glass_pixels": int(areas[position]), "threads": {}}
    before = torch.get_num_threads()
    try:
        with torch.inference_mode():
            for threads in threads_list:
                torch.set_num_threads(threads)
                load = os.getloadavg()[0]
                analytic_ms, lookup_ms = median_ms(prior), median_ms(projection_lookup)
                out["threads"][str(threads)] = {"analytic_ms": analytic_ms, "projection_lookup_ms": lookup_ms,
                                                "total_ms": analytic_ms + lookup_ms, "load_average_1min": load}
            torch.set_num_threads(1)
            profile = cProfile.Profile()
            profile.enable()
            for _ in range(3):
                prior()
            profile.disable()
    finally:
        torch.set_num_threads(before)
    stats = pstats.Stats(profile)
    total = stats.total_tt
    parts = {"exit from the glass (Wyman 2005 + refinement)": "exit_layer", "screen-space marches": "march",
             "G-buffer tables (denormalise, depth, footprints)": "__init__"}
    shares = {}
    for label, function in parts.items():
        cumulative = sum(entry[3] for key, entry in stats.stats.items()
                         if key[2] == function and key[0].endswith("analytic.py"))
        shares[label] = cumulative / total if total else None
    out["time_shares_1_thread"] = shares
    return out


def run(work_root=None, out="bench/results"):
    import torch

    from ..formats import contract
    from ..ml.eval.score import format_scores, score
    from .workspace import DEFAULT_WORK, Workspace

    torch.set_num_threads(1)
    work = Workspace(work_root or DEFAULT_WORK)
    drafts, speed = _datasets(work)
    accuracy = {}
    for scene, dataset in drafts.items():
        result = score(dataset, methods=["analytic", "identity", "oracle"], split="test")
        print(format_scores(result))
        rows = {row["name"]: row for row in result["rows"]}
        ratio = rows["analytic"]["albedo_l1"] / rows["oracle"]["albedo_l1"]
        accuracy[scene] = {"score": result, "analytic_over_oracle": ratio, "target": TARGET_RATIO[scene],
                           "met": ratio <= TARGET_RATIO[scene]}
    accuracy["hemisphere"]["split"] = _hemisphere_split(drafts["hemisphere"])
    timing = {str(r): _timing(dataset, (1, 2)) for r, dataset in speed.items()}
    result = {"accuracy": accuracy, "timing": timing, "machine": {"cpu_count": os.cpu_count()},
              "notes": ["timings on a shared 2-core machine under load from other jobs (1-minute load average "
                        "recorded with each); batch 1, torch.inference_mode, median of warm repeats",
                        "accuracy: L1 of the R-buffer against the ray-traced refracted albedo (target.albedo) on "
                        "supervised glass pixels of the test split (ml/eval/rbuffer_metrics.py), via ml/eval/score.py",
                        "the prior is a few thousand tensor operations per frame (refinement steps, march chunks, "
                        "TIR retries), independent of the pixel count: at 64 px their fixed cost (tens of "
                        "microseconds each in eager PyTorch) is most of the time; at 256 px the march's gathers "
                        "and arithmetic over glass pixels x steps are",
                        "2-thread rows: the machine's 2 cores were already busy with other jobs (load average "
                        "column), so a second torch thread mostly waits; compare the 1-thread rows"]}
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(out_dir / "analytic.json", result)
    contract.atomic_write_text(out_dir / "analytic.md", markdown(result))
    print(markdown(result))
    return result


def markdown(result) -> str:
    lines = ["# `analytic` refraction prior: accuracy and speed", "",
             "Written by `python -m ssnrb.bench.analytic_numbers` (bench/analytic_numbers.py).", "",
             "## L1 against the ray-traced refracted albedo (test split, draft 64x64)", "",
             "| scene | frames | glass px | analytic | identity | oracle | analytic / oracle | target | met |",
             "|---|---|---|---|---|---|---|---|---|"]
    for scene, entry in result["accuracy"].items():
        rows = {row["name"]: row for row in entry["score"]["rows"]}
        lines.append(f"| {scene} | {entry['score']['frames']} | {entry['score']['glass_pixels']} | "
                     f"{rows['analytic']['albedo_l1']:.4f} | {rows['identity']['albedo_l1']:.4f} | "
                     f"{rows['oracle']['albedo_l1']:.4f} | {entry['analytic_over_oracle']:.3f}x | "
                     f"<= {entry['target']}x | {'yes' if entry['met'] else 'no'} |")
    lines += ["", "Failure reasons of the prior (share of glass pixels) and R.L1:", "",
              "| scene | R.L1 | ok | off-screen | no hit | TIR |", "|---|---|---|---|---|---|"]
    for scene, entry in result["accuracy"].items():
        row = next(r for r in entry["score"]["rows"] if r["name"] == "analytic")
        shares = row["reasons"]
        lines.append(f"| {scene} | {row['r_l1']:.4f} | {100 * shares['ok']:.1f} % | {100 * shares['off-screen']:.1f} % "
                     f"| {100 * shares['no hit']:.1f} % | {100 * shares['total internal reflection']:.1f} % |")
    split = result["accuracy"]["hemisphere"].get("split")
    if split:
        lines += ["", "Hemisphere, by where the traced target lies (the shell's far wall is in no buffer):", "",
                  "| pixels | share | analytic | oracle | analytic / oracle |", "|---|---|---|---|---|"]
        for label, entry in split.items():
            lines.append(f"| {label} | {100 * entry['share']:.1f} % | {entry['analytic']:.4f} | {entry['oracle']:.4f} "
                         f"| {entry['analytic'] / entry['oracle']:.2f}x |")
    lines += ["", "## ms per frame: analytic + W2S + lookup (bunny, batch 1)", "",
              "| resolution | glass px | threads | analytic ms | W2S + lookup ms | total ms | load avg |",
              "|---|---|---|---|---|---|---|"]
    for resolution, entry in result["timing"].items():
        for threads, t in entry["threads"].items():
            lines.append(f"| {resolution} | {entry['glass_pixels']} | {threads} | {t['analytic_ms']:.1f} | "
                         f"{t['projection_lookup_ms']:.2f} | {t['total_ms']:.1f} | {t['load_average_1min']:.1f} |")
    lines += ["", "Where the time goes (1 thread, share of the prior's time, cProfile):", ""]
    for resolution, entry in result["timing"].items():
        shares = ", ".join(f"{label} {100 * share:.0f} %" for label, share in entry["time_shares_1_thread"].items()
                           if share is not None)
        lines.append(f"- {resolution}: {shares}")
    lines += [""] + [f"- {note}" for note in result["notes"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ssnrb.bench.analytic_numbers", description=__doc__.split("\n")[0])
    parser.add_argument("--work", help="work folder (default bench/work)")
    parser.add_argument("--out", default="bench/results")
    args = parser.parse_args(argv)
    run(args.work, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
