"""Memory of a long export, and an export killed half-way and resumed against an unbroken one.

    ./run ssnrb bench export-memory [--frames 1000] [--work bench/work] [--out bench/results]
        -> bench/results/export_memory.{json,png}

The bunny template (``scene new --template bunny``) is exported with the draft preset at 64 px for
``--frames`` frames (default 1000; beauty at the preset's 16 spp, and the test frames' reference beauty
at its 1024 spp) in a child process of its own, so that the memory measured is the export's alone. Its
progress callback writes, after every SAMPLE_EVERY-th frame is on disk (and after the first, and before
the export starts), the process's resident memory (VmRSS) and its peak so far (VmHWM) from
/proc/self/status, the seconds since the export began, and the number of Blender data-blocks of the kinds
that grow when an export leaks (images, meshes, materials, ...), as one JSON line.

Target (issue #29): VmRSS after frame ``--frames`` is at most TARGET_RATIO times VmRSS after frame
EARLY_FRAME.

Then the same export into a second folder is killed with SIGKILL once half its frames are on disk (the
frames folder is polled from here, so the kill lands wherever the export happens to be), and the same
command is run again to resume it. formats.dataset_folder.dataset_digest of the two folders must agree.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

TEMPLATE = "bunny"
PRESET = "draft"
RESOLUTION = 64
DEFAULT_FRAMES = 1000
SAMPLE_EVERY = 50
EARLY_FRAME = 100
TARGET_RATIO = 1.1
CHILD_MARK = "EXPORT_MEMORY "
KILL_TIMEOUT_S = 3 * 3600
BLENDER_DATA = ("images", "meshes", "materials", "objects", "node_groups", "textures", "worlds", "lights",
                "cameras", "scenes")


def process_memory_mib(status_path: str = "/proc/self/status") -> tuple[float, float]:
    """(VmRSS, VmHWM) in MiB: resident memory now and its peak so far."""
    values = {}
    with open(status_path) as handle:
        for line in handle:
            key, _, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                values[key] = int(rest.split()[0]) / 1024.0  # kB
    return values["VmRSS"], values["VmHWM"]


def memory_verdict(samples: list[dict], early: int, late: int, target: float = TARGET_RATIO) -> dict:
    """RSS (and peak) after frame ``early`` against after frame ``late``: the ratio and whether it is <= target."""
    by_frame = {s["frame"]: s for s in samples}
    missing = [f for f in (early, late) if f not in by_frame]
    if missing:
        raise ValueError(f"no memory sample at frame(s) {missing}; sampled {sorted(by_frame)}")
    a, b = by_frame[early], by_frame[late]
    ratio = b["rss_mib"] / a["rss_mib"]
    return {"early_frame": early, "late_frame": late, f"rss_at_{early}": a["rss_mib"], f"rss_at_{late}": b["rss_mib"],
            "ratio": ratio, f"peak_rss_at_{early}": a["peak_rss_mib"], f"peak_rss_at_{late}": b["peak_rss_mib"],
            "peak_ratio": b["peak_rss_mib"] / a["peak_rss_mib"], "target": target, "met": bool(ratio <= target)}


def _child(blend: str, out: str, frames: int, resolution: int, samples_path: str, every: int,
           reference_spp: int | None = None) -> None:
    """The export itself (what ``ssnrb export BLEND --out OUT --preset draft --frames F --res R`` runs), with a
    memory sample per ``every`` frames appended to ``samples_path``; prints CHILD_MARK + its summary."""
    import bpy

    from ..ssnrb_addon.dataset_export import ExportSettings, export_scene
    from ..ssnrb_addon.scene_file import open_scene

    scene, scene_file = open_scene(blend, inside_blender=False)
    settings = ExportSettings(out=out, preset=PRESET, frames=frames, resolution=resolution, seed=scene.ssnrb.seed,
                              reference_spp=reference_spp)
    start = time.perf_counter()

    with open(samples_path, "a") as log:
        def sample(frame: int, timings: dict | None = None) -> None:
            rss, peak = process_memory_mib()
            counts = {name: len(getattr(bpy.data, name)) for name in BLENDER_DATA}
            log.write(json.dumps({"frame": frame, "rss_mib": rss, "peak_rss_mib": peak, "pid": os.getpid(),
                                  "seconds": time.perf_counter() - start, "timings": timings or {},
                                  "blender_data": counts}) + "\n")
            log.flush()

        def progress(done: int, total: int, timings: dict) -> None:
            frame = frames - total + done  # frames on disk (a resumed export's work starts after the done ones)
            if frame % every == 0 or done == 1 or done == total:
                sample(frame, timings)

        sample(sum(1 for i in range(frames) if (Path(out) / "frames" / f"{i:06d}" / "frame.json").is_file()))
        summary = export_scene(scene, settings, progress=progress, scene_file=scene_file)
    print(CHILD_MARK + json.dumps({"rendered": len(summary.rendered), "skipped": len(summary.skipped),
                                   "references": len(summary.references), "seconds": summary.seconds,
                                   "seconds_per_call": summary.seconds_per_call,
                                   "blender": bpy.app.version_string}), flush=True)


def child_command(blend, out, frames: int, resolution: int, samples_path, every: int = SAMPLE_EVERY,
                  reference_spp: int | None = None) -> list[str]:
    arguments = [blend, out, frames, resolution, samples_path, every] + ([] if reference_spp is None
                                                                          else [reference_spp])
    return [sys.executable, "-m", __name__, *map(str, arguments)]


def _finish(process: subprocess.Popen, what: str) -> dict:
    output, _ = process.communicate()
    lines = [line for line in output.splitlines() if line.startswith(CHILD_MARK)]
    if process.returncode or not lines:
        raise RuntimeError(f"{what} failed (exit {process.returncode}):\n{output[-4000:]}")
    return json.loads(lines[-1][len(CHILD_MARK):])


def run_export(command: list[str], what: str) -> dict:
    """Run a child export to its end -> its summary."""
    return _finish(subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True), what)


def frames_on_disk(dataset: Path) -> list[int]:
    from ..formats import dataset_folder

    frames = dataset / "frames"
    names = [p.name for p in frames.iterdir() if p.name.isdigit()] if frames.is_dir() else []
    return sorted(int(n) for n in names if dataset_folder.frame_is_done(dataset, int(n)))


def kill_after(command: list[str], dataset: Path, frames_done: int, timeout_s: float = KILL_TIMEOUT_S,
               after_s: float = 0.0) -> dict:
    """Start the child export; SIGKILL it ``after_s`` seconds after ``frames_done`` frames are on disk -> what
    the kill left: frames on disk and in the manifest, staging folders and temp files."""
    from ..formats import contract

    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + timeout_s
    last = contract.frame_dir(dataset, frames_done - 1) / contract.FRAME_META_FILE
    while not last.is_file():
        if process.poll() is not None or time.time() > deadline:
            process.kill()
            output, _ = process.communicate()
            raise RuntimeError(f"the export to kill ended or stalled before frame {frames_done} "
                               f"(exit {process.returncode}):\n{output[-4000:]}")
        time.sleep(0.02)
    time.sleep(after_s)
    os.kill(process.pid, signal.SIGKILL)
    process.communicate()
    on_disk = frames_on_disk(dataset)
    manifest = contract.read_manifest(dataset)
    return {"frames_on_disk": len(on_disk), "frames_done_in_manifest": len(contract.done_frames(manifest)),
            "left_behind": sorted(str(p.relative_to(dataset)) for p in dataset.rglob(".*")
                                  if p.name != ".dataset.lock")}


def read_samples(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def compare_digests(a: Path, b: Path) -> dict:
    from ..formats.dataset_folder import dataset_digest, dataset_file_digests

    parts_a, parts_b = dataset_file_digests(a), dataset_file_digests(b)
    differing = sorted(n for n in set(parts_a) | set(parts_b) if parts_a.get(n) != parts_b.get(n))
    return {"unbroken": dataset_digest(a), "killed_and_resumed": dataset_digest(b), "files": len(parts_a),
            "differing": differing[:20], "differing_count": len(differing), "equal": not differing}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    verdict = result["verdict"]
    early = verdict["early_frame"]
    fig, axis = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    samples = [s for s in result["samples"] if s["frame"] > 0]
    frames = [s["frame"] for s in samples]
    axis.plot(frames, [s["peak_rss_mib"] for s in samples], color="tab:red", lw=1.4, marker=".",
              label="peak RSS (VmHWM)")
    axis.plot(frames, [s["rss_mib"] for s in samples], color="tab:blue", lw=1.6, marker="o", ms=3,
              label="RSS (VmRSS)")
    resumed = [s for s in result["kill_resume"]["samples"] if s["frame"] > 0]
    if resumed:
        for pid in dict.fromkeys(s["pid"] for s in resumed):
            run = [s for s in resumed if s["pid"] == pid]
            axis.plot([s["frame"] for s in run], [s["rss_mib"] for s in run], color="tab:gray", lw=0.9, ls=":",
                      label="RSS, export killed at frame {} and resumed".format(result["kill_resume"]["kill_at"])
                      if pid == resumed[0]["pid"] else None)
    limit = verdict["target"] * verdict[f"rss_at_{early}"]
    axis.axhline(limit, color="k", ls="--", lw=0.9, label=f"{verdict['target']}x RSS at frame {early}")
    axis.axvline(early, color="k", lw=0.5, alpha=0.4)
    settings = result["settings"]
    axis.set_title(f"ssnrb export memory: {settings['template']}, {settings['preset']} preset, "
                   f"{settings['resolution']} px, {settings['frames']} frames (ratio {verdict['ratio']:.3f})",
                   fontsize=9)
    axis.set_xlabel("frames on disk")
    axis.set_ylabel("MiB")
    top = max(max(s["peak_rss_mib"] for s in samples), limit)
    axis.set_ylim(0, top * 1.12)
    axis.set_xlim(0, settings["frames"] * 1.01)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def run_bench(work_root=None, out="bench/results", frames: int = DEFAULT_FRAMES, progress=print) -> dict:
    from ..formats import contract
    from ..vocabulary import PRESETS
    from .stats import machine_facts
    from .workspace import DEFAULT_WORK, Workspace

    if frames < EARLY_FRAME or frames % SAMPLE_EVERY:
        raise ValueError(f"--frames must be a multiple of {SAMPLE_EVERY} and at least {EARLY_FRAME}")
    work = Workspace(work_root or DEFAULT_WORK, progress=progress)
    blend = work.scene(TEMPLATE)
    root = work.root / "export_memory"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    unbroken, killed = root / "unbroken", root / "killed"
    started = time.perf_counter()

    progress(f"export {frames} frames of {TEMPLATE} at {RESOLUTION} px (draft), RSS every {SAMPLE_EVERY} frames")
    summary = run_export(child_command(blend, unbroken, frames, RESOLUTION, root / "unbroken.jsonl"),
                         "the measured export")
    samples = read_samples(root / "unbroken.jsonl")
    verdict = memory_verdict(samples, EARLY_FRAME, frames)
    progress(f"RSS {verdict[f'rss_at_{EARLY_FRAME}']:.1f} MiB at frame {EARLY_FRAME}, "
             f"{verdict[f'rss_at_{frames}']:.1f} MiB at frame {frames}: ratio {verdict['ratio']:.3f} "
             f"(target <= {TARGET_RATIO}: {'met' if verdict['met'] else 'NOT met'})")

    kill_at = frames // 2
    progress(f"the same export into a new folder, SIGKILL once frame {kill_at} is on disk, then resumed")
    command = child_command(blend, killed, frames, RESOLUTION, root / "killed.jsonl")
    after_kill = kill_after(command, killed, kill_at)
    resumed = run_export(command, "the resumed export")
    comparison = compare_digests(unbroken, killed)
    manifest = contract.read_manifest(killed)
    kill_resume = {"kill_at": kill_at, **after_kill, "resumed": resumed,
                   "frames_done_after_resume": len(contract.done_frames(manifest)),
                   "left_behind_after_resume": sorted(str(p.relative_to(killed)) for p in killed.rglob(".*")
                                                      if p.name != ".dataset.lock"),
                   "digest": comparison, "samples": read_samples(root / "killed.jsonl")}
    kill_resume["met"] = bool(comparison["equal"] and kill_resume["frames_done_after_resume"] == frames
                              and not kill_resume["left_behind_after_resume"])
    progress(f"killed at {after_kill['frames_on_disk']} frames on disk ({after_kill['frames_done_in_manifest']} "
             f"done in the manifest), resumed: {resumed['rendered']} rendered, {resumed['skipped']} skipped; "
             f"digest unbroken {comparison['unbroken'][:16]}, killed+resumed {comparison['killed_and_resumed'][:16]}"
             f": {'equal' if comparison['equal'] else 'DIFFERENT ' + ', '.join(comparison['differing'][:5])}")

    renders = [s for s in samples if s["frame"] > 0]
    per_frame = (renders[-1]["seconds"] - renders[0]["seconds"]) / (renders[-1]["frame"] - renders[0]["frame"])
    result = {
        "machine": machine_facts(blender=summary["blender"]),
        "settings": {"template": TEMPLATE, "preset": PRESET, "resolution": RESOLUTION, "frames": frames,
                     "sample_every": SAMPLE_EVERY, "spp": PRESETS[PRESET]["spp"],
                     "reference_spp": PRESETS[PRESET]["reference_spp"],
                     "reference_frames": summary["references"]},
        "measure": "VmRSS and VmHWM of the export process (/proc/self/status) after each sampled frame is "
                   "written; frame 0: after the scene is opened, before the export",
        "verdict": verdict,
        "peak_rss_mib": max(s["peak_rss_mib"] for s in samples),
        "seconds_per_frame": per_frame,
        "seconds_per_call": summary["seconds_per_call"],
        "export_seconds": summary["seconds"],
        "samples": samples,
        "kill_resume": kill_resume,
        "bench_seconds": time.perf_counter() - started,
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(out / "export_memory.json", result)
    plot(result, out / "export_memory.png")
    progress(f"peak RSS {result['peak_rss_mib']:.1f} MiB, {per_frame:.3f} s per frame (test frames' 1024-spp "
             f"references included), bench {result['bench_seconds'] / 60:.1f} min -> {out / 'export_memory.json'}, "
             f"{out / 'export_memory.png'}")
    return result


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out, getattr(args, "frames", None) or DEFAULT_FRAMES)
    return 0 if result["verdict"]["met"] and result["kill_resume"]["met"] else 1


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], int(sys.argv[6]),
           int(sys.argv[7]) if len(sys.argv) > 7 else None)
