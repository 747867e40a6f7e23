"""Stability where methods fail: ``python -m ssnrb bench stability``.

    python -m ssnrb bench stability [--work bench/work] [--out bench/results] [--steps 500]

One small case per known failure; each reports every method's R-buffer metrics
(ml/eval/rbuffer_metrics: R.L1, L1 vs the ray-traced albedo, off-screen fraction,
NDC / coordinate / UV errors ...) and, per method, ``finite`` (no NaN/inf in its
output, R-buffer or metrics) and ``crashed`` (the error text, instead of aborting the
suite). Methods: every B method of ml/models.METHODS (ssnrb, screen, uv, and hybrid when
present) plus the references identity and oracle (and hybrid_oracle when present).

Cases (scenes in ssnrb_addon/scenes/failure_cases.py; strata from ml/refraction/strata.py):

- ``uv_atlas_vs_smooth``: bunny with its xatlas atlas vs a smooth UV map (32², 48 frames);
- ``offscreen``: a prism at the frame edge bends most rays out of the frame; metrics on
  all pixels and on the off-screen stratum;
- ``occluded``: a prism bends rays onto a wall region a pillar hides from the camera;
  metrics on the occluded (and off-screen) strata;
- ``tir``: a prism at IOR 2.0, many glass pixels without a target; the invalid fraction,
  and what each method puts there (finite? R-buffer L1 vs identity);
- ``layers``: 1, 2, 3, 5 tilted glass panes, one dataset and one set of runs per count;
- ``tinted``, ``frosted``: the built-in templates of coloured glass (Volume Absorption sphere beside a
  clear slab) and of a rough pane (roughness 0.3); the refraction targets ignore tint and roughness, so
  these score B's geometry on glass an artist makes;
- ``gem``: the built-in template of five faceted stones at IOR 2.42, where most paths reflect inside the
  stone and so have no target (the invalid stratum), as in ``tir`` but on the shapes jewellery has;
- ``zoom``: the shared bunny draft test frames with screen texture scale 4 vs 1;
- ``out_of_range``: the shared bunny runs on frames with camera orbit and glass offsets
  widened 1.8x (scored in the training box: the dataset's own box would normalise the
  inputs differently), vs their in-range test frames;
- ``flicker``: the shared bunny runs along a 24-frame camera path (glass, light fixed):
  mean over consecutive pairs of |(pred_t - pred_t-1) - (truth_t - truth_t-1)| on pixels
  with a supervised target in both frames, and the mean frame-to-frame change of the
  per-frame L1; truth: the ray-traced albedo, and (``own_reference``) the method's own
  R.L1 reference, on which the oracle scores 0;
- ``seeds``: every method trained with seeds 0, 1, 2 on the 32² bunny atlas dataset:
  mean and standard deviation of R.L1 and albedo L1.

Case runs are 32², 48 frames, size s, 0.6 x ``--steps`` steps; the shared bunny runs
(``bunny_draft``, ``{method}_s_seed0``, 500 steps, batch 4, lr 2e-3) are those of
``bench pareto``, so whichever bench runs first trains them. Case metrics are on the
held-out frames ('val' and 'test': 8 of 48; validation only logs during training).
Writes bench/results/stability.json and stability.md and prints the tables.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

SHARED_DATASET = "bunny_draft"
SHARED_SIZE = "s"
DEFAULT_STEPS = 500
BATCH_SIZE = 4
LEARNING_RATE = 2e-3
CASE_SIZE = "s"
CASE_RESOLUTION = 32
CASE_FRAMES = 48
# case runs are 32² (a quarter of the shared 64² pixels): 0.6 of the shared budget keeps the
# suite inside its 25-minute target on 2 cores and still lets every method learn the case
CASE_STEP_FRACTION = 0.6
SEEDS = (0, 1, 2)
LAYER_COUNTS = (1, 2, 3, 5)
HELD_OUT = ("val", "test")
SCORE_BATCH = 8
RESULT_JSON = "stability.json"
RESULT_MD = "stability.md"
TABLE_METRICS = ("r_l1", "albedo_l1", "offscreen_fraction", "ndc_error", "coordinate_error", "uv_error",
                 "fallback_fraction")


def b_methods() -> tuple[str, ...]:
    from ..ml.models.generator import METHODS

    return tuple(m for m in ("ssnrb", "screen", "uv", "hybrid") if m in METHODS)


def reference_names() -> tuple[str, ...]:
    from ..ml.refraction.references import REFERENCES

    return tuple(r for r in ("identity", "analytic", "oracle", "hybrid_oracle") if r in REFERENCES)


def case_steps(steps: int) -> int:
    return max(1, round(steps * CASE_STEP_FRACTION))


# -- scoring -------------------------------------------------------------------------------------

def load_frames(dataset, splits=HELD_OUT, bounds_from=None) -> list:
    """RefractionFrames of ``splits`` (those with frames); ``bounds_from``: a dataset whose box normalises these.

    A model sees positions normalised by the box it was trained in; scoring it on another
    dataset of the same scene (wider ranges, a camera path) needs the training box.
    """
    from ..formats import contract
    from ..ml.data.refraction_frames import RefractionFrames

    manifest = contract.read_manifest(dataset)
    if bounds_from is not None:
        manifest = {**manifest, "bounds": contract.read_manifest(bounds_from)["bounds"]}
    return [RefractionFrames(dataset, split, manifest=manifest) for split in splits
            if contract.frames_of_split(manifest, split)]


def _object_textures(frames):
    from ..errors import SsnrbError

    try:
        return frames.object_textures()
    except SsnrbError:  # no textured object: the uv lookups cannot run, the others still can
        return None


def _finite(*tensors) -> bool:
    import torch

    return all(bool(torch.isfinite(t.float()).all()) for t in tensors if t is not None)


def predictions(source, frames):
    """Yield (batch, result, finite) for a generator or a reference name over one RefractionFrames."""
    import torch

    from ..ml.models.inference import generator_output, model_bounds, rbuffer_from_output
    from ..ml.refraction.references import reference_result
    from ..ml.models.blocks import RBufferNetwork

    is_model = isinstance(source, RBufferNetwork)
    textures = _object_textures(frames)
    bounds = (model_bounds(source) or frames.bounds) if is_model else frames.bounds
    with torch.no_grad():
        for start in range(0, len(frames), SCORE_BATCH):
            batch = frames.batch(range(start, min(start + SCORE_BATCH, len(frames))))
            if is_model:
                output = generator_output(source, batch).float()
                result = rbuffer_from_output(source.config.method, output, batch, bounds, textures)
            else:
                output = None
                result = reference_result(source, batch, bounds, textures)
            finite = _finite(output, result["rbuffer_texture"], result.get("coordinates"))
            yield batch, result, finite


def score(source, frames_list: list, strata=("offscreen", "occluded", "invalid")) -> dict:
    """Metrics of one method on frames, overall and per stratum (ml/refraction/strata.py), plus ``finite``.

    ``strata`` entries: ``{"fraction": share of supervised glass pixels (of glass pixels for
    invalid), metrics ...}``; the invalid stratum has no target, so it reports
    ``rbuffer_vs_identity_l1`` (how far the R-buffer moves from refraction ignored) and
    whether the output there is finite.
    """
    import torch

    from ..ml.refraction import strata as strata_module
    from ..ml.eval.rbuffer_metrics import MaskedMean, rbuffer_metrics
    from ..ml.models.blocks import RBufferNetwork
    from ..ml.refraction.projection import identity

    method = source.config.method if isinstance(source, RBufferNetwork) else source
    overall: dict = {}
    per_stratum = {name: {} for name in strata}
    counts = {name: MaskedMean() for name in strata}
    identity_gap, invalid_finite = MaskedMean(), True
    finite = True
    if isinstance(source, RBufferNetwork):
        source.eval()
    for frames in frames_list:
        textures = _object_textures(frames)
        for batch, result, batch_finite in predictions(source, frames):
            finite &= batch_finite
            rbuffer_metrics(method, result, batch, overall, textures, frames.bounds)
            masks = strata_module.strata_masks(batch, frames.bounds)
            glass = batch["glass_mask"] > 0.5
            for name in strata:
                if name == "invalid":
                    counts[name].add(masks["invalid"].float(), glass)
                    height, width = glass.shape[-2:]
                    ignored = identity(batch["screen"], height, width)[0] * glass
                    gap = (result["rbuffer_texture"] - ignored).abs().mean(dim=1, keepdim=True)
                    identity_gap.add(gap, masks["invalid"])
                    invalid_finite &= bool(torch.isfinite(result["rbuffer_texture"][masks["invalid"].expand_as(
                        result["rbuffer_texture"])]).all())
                    continue
                counts[name].add(masks[name].float(), masks["supervised"])
                rbuffer_metrics(method, result, batch, per_stratum[name], textures, frames.bounds, where=masks[name])
    metrics = {name: accumulator.value() for name, accumulator in overall.items()}
    out = dict(metrics)
    out["strata"] = {}
    for name in strata:
        entry = {"fraction": counts[name].value()}
        if name == "invalid":
            entry.update(rbuffer_vs_identity_l1=identity_gap.value(), finite=invalid_finite)
        else:
            entry.update({k: a.value() for k, a in per_stratum[name].items()})
        out["strata"][name] = entry
    out["finite"] = finite and _all_finite_numbers(out)
    return out


def _all_finite_numbers(value) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_all_finite_numbers(v) for v in value.values())
    return True


def flicker(sequence) -> dict:
    """Temporal flicker of consecutive (prediction, truth, mask) frames, each (3,H,W), (3,H,W), (1,H,W) bool.

    ``flicker``: mean over consecutive pairs of |(pred_t - pred_t-1) - (truth_t - truth_t-1)|
    on pixels masked in both frames (a method that tracks the truth scores 0 even when the
    image changes); ``error_change``: mean |e_t - e_t-1| of the per-frame L1 e_t on the
    frame's mask (the frame-to-frame error change); ``pairs``: pairs with any pixel in both.
    """
    from ..ml.eval.rbuffer_metrics import MaskedMean

    pixelwise, error_change, errors, pairs = MaskedMean(), [], [], 0
    previous = None
    for prediction, truth, mask in sequence:
        mask = mask.bool()
        pixels = float(mask.sum())
        errors.append(float(((prediction - truth).abs().mean(0, keepdim=True) * mask).sum()) / pixels
                      if pixels else None)
        if previous is not None:
            both = mask & previous[2]
            if bool(both.any()):
                change = ((prediction - previous[0]) - (truth - previous[1])).abs().mean(0, keepdim=True)
                pixelwise.add(change[None], both[None])
                pairs += 1
        previous = (prediction, truth, mask)
    error_change = [abs(b - a) for a, b in zip(errors, errors[1:]) if a is not None and b is not None]
    return {"flicker": pixelwise.value(), "error_change": statistics.fmean(error_change) if error_change else None,
            "pairs": pairs}


def flicker_of(source, frames_list: list) -> dict:
    """flicker() of a method over every frame of frames_list, in frame-index order, against two truths.

    ``flicker`` / ``error_change``: against the ray-traced albedo (the reference shared by
    every method; the oracle's own value is the texture lookup's aliasing as the camera
    moves); ``own_reference``: the same against the method's R.L1 reference (its own lookup
    of the ray-traced target), so the oracle scores 0 and the rest is the method's own.
    """
    from ..ml.eval import rbuffer_metrics as metrics
    from ..ml.data.refraction_frames import supervised_mask
    from ..ml.models.blocks import RBufferNetwork

    method = source.config.method if isinstance(source, RBufferNetwork) else source
    lookup_of = method if method in getattr(metrics, "HYBRID_LOOKUPS", ()) else ("uv" if method == "uv" else "oracle")
    shared, own = {}, {}
    finite = True
    for frames in frames_list:
        textures = _object_textures(frames)
        for batch, result, batch_finite in predictions(source, frames):
            finite &= batch_finite
            mask = supervised_mask(batch)
            reference = metrics.reference_rbuffer(lookup_of, batch, textures, frames.bounds)
            for position, index in enumerate(batch["frame_index"].tolist()):
                prediction = result["rbuffer_texture"][position]
                shared[index] = (prediction, batch["target_albedo"][position], mask[position])
                own[index] = (prediction, reference[position], mask[position])
    result = flicker(shared[i] for i in sorted(shared))
    result["own_reference"] = flicker(own[i] for i in sorted(own))
    result["finite"] = finite and _all_finite_numbers(result)
    return result


def guarded(function, *args, **kwargs) -> dict:
    """function(...)'s dict, or {"finite": False, "crashed": error text} when it raises."""
    try:
        value = function(*args, **kwargs)
        value.setdefault("crashed", None)
        return value
    except Exception as error:  # noqa: BLE001 - the suite records every failure and goes on
        return {"finite": False, "crashed": f"{type(error).__name__}: {error}".strip()[:2000],
                "traceback_tail": traceback.format_exc().splitlines()[-3:]}


def _load(run_dir):
    """The trained B of a run folder; scoring another dataset of the same scene is intended, so no hash check."""
    from ..ml.models.checkpoint import load_generator

    return load_generator(run_dir)


def score_methods(runs: dict, frames_list: list, scorer=score, references: bool = True) -> dict:
    """Every method of ``runs`` (method -> run folder, or an error text) and every reference, guarded."""
    table = {}
    for method, run in runs.items():
        if isinstance(run, str) and run.startswith("crashed:"):
            table[method] = {"finite": False, "crashed": run[len("crashed:"):].strip()}
            continue
        table[method] = guarded(lambda: scorer(_load(run), frames_list))
    for reference in reference_names() if references else ():
        table[reference] = guarded(scorer, reference, frames_list)
    return table


# -- the suite ----------------------------------------------------------------------------------

class Suite:
    """Datasets, the training plan and the scoring of every case."""

    def __init__(self, work, steps: int):
        self.work = work
        self.steps = steps
        self.case_steps = case_steps(steps)
        self.jobs = {}          # run folder -> TrainJob
        self.failures = {}      # dataset name or run folder -> error text

    # datasets
    def case_dataset(self, scene_name: str, builder=None, template=None, uv="atlas", **export_flags):
        """Scene + 32² dataset of a case (its name), or None when building/exporting crashed."""
        name = f"{scene_name}_{CASE_RESOLUTION}"
        try:
            blend = (self.work.scene(template, uv=uv) if template else
                     self.work.scene(name=scene_name, builder=builder))
            flags = dict(frames=CASE_FRAMES, res=CASE_RESOLUTION, no_beauty=True)
            flags.update(export_flags)
            return self.work.dataset(blend, name, **flags)
        except Exception as error:  # noqa: BLE001
            self.failures[name] = f"{type(error).__name__}: {error}"
            return None

    # training plan
    def runs_for(self, data, size: str, steps: int, seed: int = 0, methods=None) -> dict:
        """method -> run folder (planned), named ``{method}_{size}_seed{seed}`` under the dataset's name."""
        from .workspace import TrainJob

        if data is None:
            return {}
        runs = {}
        for method in methods or b_methods():
            out = self.work.run_dir(data.name, f"{method}_{size}_seed{seed}")
            self.jobs[out] = TrainJob(data, out, method, size, steps=steps, seed=seed, batch_size=BATCH_SIZE,
                                      lr=LEARNING_RATE)
            runs[method] = out
        return runs

    def train(self) -> None:
        """Every planned job, ``workers`` at a time; a failed job is recorded, the others go on."""
        from concurrent.futures import ThreadPoolExecutor as Pool

        def one(job):
            try:
                self.work.train([job])
            except Exception as error:  # noqa: BLE001
                self.failures[job.out] = f"{type(error).__name__}: {error}"

        # the 64² shared runs first: they are the longest
        jobs = sorted(self.jobs.values(), key=lambda j: j.dataset.name != SHARED_DATASET)
        with Pool(max_workers=self.work.workers) as pool:
            list(pool.map(one, jobs))

    def resolved(self, runs: dict) -> dict:
        return {m: (f"crashed: {self.failures[out]}" if out in self.failures else out) for m, out in runs.items()}


def _dataset_facts(data) -> dict:
    from ..formats import contract

    manifest = contract.read_manifest(data)
    return {"path": str(data), "resolution": manifest["settings"]["resolution"],
            "texture_scale": manifest["settings"]["texture_scale"], "frames": manifest["settings"]["frames"],
            "glass_objects": len(manifest["glass"]), "content_hash": manifest["scene"].get("content_hash")}


def _seed_summary(per_seed: dict) -> dict:
    """method -> {seed: scores} -> method -> mean/std of r_l1 and albedo_l1 over the seeds that scored."""
    summary = {}
    for method, seeds in per_seed.items():
        entry = {"seeds": sorted(seeds), "finite": all(s.get("finite", False) for s in seeds.values()),
                 "crashed": [f"seed {k}: {s['crashed']}" for k, s in seeds.items() if s.get("crashed")] or None}
        for metric in ("r_l1", "albedo_l1"):
            values = [s[metric] for s in seeds.values() if isinstance(s.get(metric), float)]
            entry[f"{metric}_mean"] = statistics.fmean(values) if values else None
            entry[f"{metric}_std"] = statistics.stdev(values) if len(values) > 1 else None
            entry[f"{metric}_per_seed"] = values
        summary[method] = entry
    return summary


def _frames_outside_ranges(wide, training) -> dict:
    """How many frames of ``wide`` put the camera or a movable object outside ``training``'s variation ranges."""
    from ..formats import contract

    wide_manifest = contract.read_manifest(wide)
    variation = contract.read_manifest(training)["variation"]
    camera = variation["camera"]
    outside = 0
    frames = contract.done_frames(wide_manifest)
    for index in frames:
        meta = json.loads((contract.frame_dir(wide, index) / contract.FRAME_META_FILE).read_text(encoding="utf-8"))
        state = meta["state"]
        beyond = False
        for name, values in state["objects"].items():
            ranges = variation["movables"].get(name)
            if ranges and any(not lo - 1e-6 <= v <= hi + 1e-6 for v, lo, hi in
                              zip(values["location"], ranges["location_min"], ranges["location_max"])):
                beyond = True
        location = state["camera"].get("location")
        if location and camera.get("mode") == "ORBIT":
            offset = [a - b for a, b in zip(location, camera["target"])]
            radius = math.sqrt(sum(v * v for v in offset))
            elevation = math.asin(offset[2] / radius)
            azimuth = math.atan2(offset[0], -offset[1])
            for value, (lo, hi) in ((radius, camera["radius"]), (azimuth, camera["azimuth"]),
                                    (elevation, camera["elevation"])):
                if not lo - 1e-6 <= value <= hi + 1e-6:
                    beyond = True
        outside += beyond
    return {"frames": len(frames), "outside_training_ranges": outside}


class _Laps:
    """Seconds per stage, printed as each ends."""

    def __init__(self, progress):
        self.progress = progress
        self.started = self.since = time.monotonic()
        self.seconds = {}

    def lap(self, name: str) -> float:
        now = time.monotonic()
        self.seconds[name] = round(now - self.since, 1)
        self.progress(f"[{now - self.started:.0f} s] {name}: {self.seconds[name]:.0f} s")
        self.since = time.monotonic()
        return self.seconds[name]


def _bunny_variant(suite: "Suite", name: str, preset_flags: dict, builder=None):
    """The bunny draft dataset exported with other flags (or from a variant scene), None when it crashed."""
    try:
        blend = suite.work.scene(name=name, builder=builder) if builder else suite.work.scene("bunny")
        return suite.work.dataset(blend, name, "draft", **preset_flags)
    except Exception as error:  # noqa: BLE001
        suite.failures[name] = f"{type(error).__name__}: {error}"
        return None


def build_datasets(suite: "Suite") -> tuple:
    """Stage 1, scenes and datasets: (the shared bunny draft dataset or None, case name -> dataset or None)."""
    from ..ssnrb_addon.scenes import failure_cases as cases

    shared = None
    try:
        shared = suite.work.dataset(suite.work.scene("bunny"), SHARED_DATASET, "draft")
    except Exception as error:  # noqa: BLE001
        suite.failures[SHARED_DATASET] = f"{type(error).__name__}: {error}"
    data = {
        "bunny_atlas": suite.case_dataset("bunny", template="bunny", uv="atlas"),
        "bunny_smooth": suite.case_dataset("bunny_smooth", template="bunny", uv="smooth"),
        "offscreen": suite.case_dataset("offscreen", cases.offscreen_scene),
        "occluded": suite.case_dataset("occluded", cases.occluded_scene),
        "tir": suite.case_dataset("tir", cases.tir_scene),
        "tinted": suite.case_dataset("tinted", cases.BUILDERS["tinted"]),
        "frosted": suite.case_dataset("frosted", cases.BUILDERS["frosted"]),
        "gem": suite.case_dataset("gem", cases.BUILDERS["gem"]),
    }
    for count in LAYER_COUNTS:
        data[f"layers{count}"] = suite.case_dataset(f"layers{count}", cases.BUILDERS[f"layers{count}"])
    # same frames as bunny_draft (frame i depends on the seed and i only), screen texture at 1x
    data["bunny_k1"] = _bunny_variant(suite, "bunny_draft_k1", {"texture_scale": 1, "no_beauty": True})
    data["bunny_wide"] = _bunny_variant(suite, "bunny_out_of_range", {"frames": 40, "no_beauty": True},
                                        cases.bunny_out_of_range_scene)
    data["bunny_path"] = _bunny_variant(suite, "bunny_path", {"frames": cases.PATH_FRAMES, "no_beauty": True},
                                        cases.bunny_path_scene)
    return shared, data


@dataclass
class Trained:
    """What the scoring stage reads: the datasets and the runs planned (and trained) on them."""

    suite: "Suite"
    shared: Path | None
    data: dict
    shared_runs: dict
    runs: dict
    seed_runs: dict


def train_runs(suite: "Suite", shared, data: dict, steps: int) -> Trained:
    """Stage 2, the training plan, then all of it at once (the workspace's one-thread workers)."""
    shared_runs = suite.runs_for(shared, SHARED_SIZE, steps)
    runs = {name: suite.runs_for(data[name], CASE_SIZE, suite.case_steps)
            for name in ("bunny_atlas", "bunny_smooth", "offscreen", "occluded", "tir", "tinted", "frosted", "gem")
            + tuple(f"layers{n}" for n in LAYER_COUNTS)}
    seed_runs = {seed: (runs["bunny_atlas"] if seed == 0 else
                        suite.runs_for(data["bunny_atlas"], CASE_SIZE, suite.case_steps, seed=seed))
                 for seed in SEEDS}
    suite.train()
    return Trained(suite, shared, data, shared_runs, runs, seed_runs)


# Stage 3, scoring: one function per case, each reading the Trained datasets and runs

def _missing(trained: Trained, *names) -> None:
    from ..errors import SsnrbError

    gone = [n for n in names if trained.data.get(n) is None]
    if gone:
        failures = trained.suite.failures
        raise SsnrbError("datasets not built: " + "; ".join(f"{n}: {failures.get(n + '_32', failures.get(n, '?'))}"
                                                             for n in gone))


def _shared_runs(trained: Trained) -> dict:
    """The shared bunny runs, resolved; raises if their dataset was not built."""
    from ..errors import SsnrbError

    if trained.shared is None:
        raise SsnrbError(f"shared dataset {SHARED_DATASET}: {trained.suite.failures.get(SHARED_DATASET)}")
    return trained.suite.resolved(trained.shared_runs)


def _uv_case(trained: Trained) -> dict:
    _missing(trained, "bunny_atlas", "bunny_smooth")
    data, suite = trained.data, trained.suite
    return {"what": "bunny with its xatlas atlas (many charts) vs a smooth UV map; held-out frames",
            "datasets": {k: _dataset_facts(data[k]) for k in ("bunny_atlas", "bunny_smooth")},
            "methods": {variant: score_methods(suite.resolved(trained.runs[f"bunny_{variant}"]),
                                               load_frames(data[f"bunny_{variant}"]))
                        for variant in ("atlas", "smooth")}}


def _stratum_case(key: str, what: str):
    def run_case(trained: Trained) -> dict:
        _missing(trained, key)
        return {"what": what, "datasets": {key: _dataset_facts(trained.data[key])},
                "methods": score_methods(trained.suite.resolved(trained.runs[key]), load_frames(trained.data[key]))}
    return run_case


def _layers_case(trained: Trained) -> dict:
    out = {"what": "N tilted glass panes stacked in front of the wall; one dataset and one set of runs per N",
           "datasets": {}, "methods": {}}
    for count in LAYER_COUNTS:
        key = f"layers{count}"
        if trained.data[key] is None:
            out["methods"][str(count)] = {"crashed": trained.suite.failures.get(f"{key}_32")}
            continue
        out["datasets"][key] = _dataset_facts(trained.data[key])
        out["methods"][str(count)] = score_methods(trained.suite.resolved(trained.runs[key]),
                                                   load_frames(trained.data[key]))
    return out


def _zoom_case(trained: Trained) -> dict:
    _missing(trained, "bunny_k1")
    resolved = _shared_runs(trained)
    shared, k1 = trained.shared, trained.data["bunny_k1"]
    return {"what": "shared bunny runs on the same test frames with the screen texture at 4x vs 1x the "
                    "resolution (the zoomed-in camera's texture density); uv's object textures are baked "
                    "at resolution x scale too",
            "datasets": {"k4": _dataset_facts(shared), "k1": _dataset_facts(k1)},
            "methods": {"k4": score_methods(resolved, load_frames(shared, ("test",))),
                        "k1": score_methods(resolved, load_frames(k1, ("test",)))}}


def _out_of_range_case(trained: Trained) -> dict:
    from ..ssnrb_addon.scenes import failure_cases as cases

    _missing(trained, "bunny_wide")
    resolved = _shared_runs(trained)
    shared, wide = trained.shared, trained.data["bunny_wide"]
    wide_frames = load_frames(wide, ("train", "val", "test"), bounds_from=shared)
    return {"what": f"shared bunny runs on frames with orbit and glass offsets widened "
                    f"{cases.OUT_OF_RANGE_FACTOR}x, inputs normalised in the training box; vs in-range test frames",
            "datasets": {"in_range": _dataset_facts(shared), "out_of_range": _dataset_facts(wide)},
            "coverage": _frames_outside_ranges(wide, shared),
            "methods": {"in_range": score_methods(resolved, load_frames(shared, ("test",))),
                        "out_of_range": score_methods(resolved, wide_frames)}}


def _flicker_case(trained: Trained) -> dict:
    from ..ssnrb_addon.scenes import failure_cases as cases

    _missing(trained, "bunny_path")
    resolved = _shared_runs(trained)
    frames = load_frames(trained.data["bunny_path"], ("train", "val", "test"), bounds_from=trained.shared)
    return {"what": f"shared bunny runs along a {cases.PATH_FRAMES}-frame camera arc (azimuth "
                    f"{cases.PATH_AZIMUTH_DEGREES[0]:.0f}..{cases.PATH_AZIMUTH_DEGREES[1]:.0f} degrees), glass "
                    f"and light fixed; truth = ray-traced albedo",
            "datasets": {"path": _dataset_facts(trained.data["bunny_path"])},
            "methods": score_methods(resolved, frames, scorer=flicker_of)}


def _seeds_case(trained: Trained) -> dict:
    _missing(trained, "bunny_atlas")
    frames = load_frames(trained.data["bunny_atlas"])
    per_seed = {}
    for seed in SEEDS:
        for method, run in trained.suite.resolved(trained.seed_runs[seed]).items():
            per_seed.setdefault(method, {})[seed] = score_methods({method: run}, frames, references=False)[method]
    return {"what": "every method trained with seeds 0, 1, 2 on the 32² bunny atlas dataset, held-out frames",
            "datasets": {"bunny_atlas": _dataset_facts(trained.data["bunny_atlas"])},
            "methods": _seed_summary(per_seed)}


CASES = (
    ("uv_atlas_vs_smooth", _uv_case),
    ("offscreen", _stratum_case("offscreen", "prism at the frame edge bending most rays out of the frame")),
    ("occluded", _stratum_case("occluded", "prism bending rays onto a wall region hidden by a pillar")),
    ("tir", _stratum_case("tir", "prism at IOR 2.0: many glass pixels totally internally reflected")),
    ("tinted", _stratum_case("tinted", "tinted template: Volume Absorption sphere beside a clear slab")),
    ("frosted", _stratum_case("frosted", "frosted template: a pane at roughness 0.3 before a checker wall")),
    ("gem", _stratum_case("gem", "gem template: five faceted stones at IOR 2.42, most paths reflected inside")),
    ("layers", _layers_case),
    ("zoom", _zoom_case),
    ("out_of_range", _out_of_range_case),
    ("flicker", _flicker_case),
    ("seeds", _seeds_case),
)


def score_cases(trained: Trained, laps: _Laps) -> dict:
    """Stage 3, case by case; a case that raises is recorded as crashed and the suite goes on."""
    results = {}
    for name, function in CASES:
        try:
            results[name] = function(trained)
        except Exception as error:  # noqa: BLE001
            results[name] = {"crashed": f"{type(error).__name__}: {error}",
                             "traceback_tail": traceback.format_exc().splitlines()[-3:]}
        results[name]["seconds_scoring"] = round(time.monotonic() - laps.since, 1)
        laps.lap(f"case {name}")
    return results


def assemble_result(results: dict, suite: "Suite", steps: int, workers: int, laps: _Laps, load_before) -> dict:
    """Stage 4, the record: cases, failures, budgets, machine and seconds."""
    import torch

    return {
        "what": "stability suite (issue 5 item 2): every method on one small case per known failure",
        "cases": results,
        "failures": {str(k): v for k, v in suite.failures.items()},
        "all_finite": all(_case_finite(c) for c in results.values()),
        "any_crashed": sorted(name for name, c in results.items() if _case_crashed(c)),
        "budgets": {"shared_runs": {"dataset": SHARED_DATASET, "size": SHARED_SIZE, "steps": steps,
                                    "batch_size": BATCH_SIZE, "lr": LEARNING_RATE, "seed": 0},
                    "case_runs": {"size": CASE_SIZE, "steps": suite.case_steps, "batch_size": BATCH_SIZE,
                                  "lr": LEARNING_RATE, "resolution": CASE_RESOLUTION, "frames": CASE_FRAMES,
                                  "scored_splits": list(HELD_OUT)},
                    "seeds": list(SEEDS), "layer_counts": list(LAYER_COUNTS), "workers": workers,
                    "torch_threads_per_process": 1},
        "methods": list(b_methods()), "references": list(reference_names()),
        "machine": {"machine": platform.machine(), "processor": platform.processor(), "cpus": os.cpu_count(),
                    "python": platform.python_version(), "torch": torch.__version__,
                    "load_average_at_start": list(load_before) if load_before else None,
                    "load_average_at_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "seconds": {**laps.seconds, "total": round(time.monotonic() - laps.started, 1)},
        "notes": ["case metrics on the held-out 'val' and 'test' frames (validation only logs during training)",
                  "strata (ml/refraction/strata.py): offscreen = target outside the view; occluded = a nearer opaque surface at "
                  "the target's pixel; fractions are of supervised glass pixels (invalid: of glass pixels)",
                  "finite: no NaN/inf in outputs, R-buffers or metrics; crashed: the error instead of aborting",
                  "models are loaded without the dataset content-hash check where they score another dataset of "
                  "the same scene (zoom, out_of_range, flicker): intended"],
    }


def run_suite(work_root=None, out="bench/results", steps: int = DEFAULT_STEPS, workers: int = 2,
              progress=print) -> dict:
    """The suite by stage: datasets, training, scoring case by case, then the record (JSON and Markdown)."""
    import torch

    from ..errors import SsnrbError
    from ..formats import contract
    from .workspace import DEFAULT_WORK, Workspace

    if steps < 1:
        raise SsnrbError(f"bench stability: --steps must be positive, got {steps}")
    torch.set_num_threads(1)
    laps = _Laps(progress)
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    suite = Suite(Workspace(work_root or DEFAULT_WORK, workers=workers, progress=progress), steps)

    laps.since = time.monotonic()
    shared, data = build_datasets(suite)
    laps.lap("datasets")
    trained = train_runs(suite, shared, data, steps)
    laps.lap("training")
    results = score_cases(trained, laps)
    result = assemble_result(results, suite, steps, workers, laps, load_before)

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(out_dir / RESULT_JSON, result)
    contract.atomic_write_text(out_dir / RESULT_MD, format_markdown(result))
    return result


def _walk_methods(case: dict):
    """Yield every method entry of a case (nested per variant where the case has variants)."""
    methods = case.get("methods") or {}
    for value in methods.values():
        if isinstance(value, dict) and ("finite" in value or "crashed" in value):
            yield value
        elif isinstance(value, dict):
            yield from (v for v in value.values() if isinstance(v, dict))


def _case_finite(case: dict) -> bool:
    return not case.get("crashed") and all(m.get("finite", False) for m in _walk_methods(case))


def _case_crashed(case: dict) -> bool:
    return bool(case.get("crashed")) or any(m.get("crashed") for m in _walk_methods(case))


# -- tables -------------------------------------------------------------------------------------

def _cell(value, digits=4) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _method_table(methods: dict, strata: tuple = ()) -> list[str]:
    columns = ["r_l1", "albedo_l1", "offscreen_fraction"]
    headers = ["method", "R.L1", "L1 vs albedo", "flagged"]
    for name in strata:
        columns += [f"{name}.fraction", f"{name}.albedo_l1" if name != "invalid" else f"{name}.rbuffer_vs_identity_l1"]
        headers += [f"{name} frac", f"{name} L1 vs albedo" if name != "invalid" else f"{name}: R vs identity"]
    headers += ["finite", "crashed"]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for method, entry in methods.items():
        cells = []
        for column in columns:
            if "." in column:
                stratum, key = column.split(".", 1)
                cells.append(_cell(((entry.get("strata") or {}).get(stratum) or {}).get(key)))
            else:
                cells.append(_cell(entry.get(column)))
        crashed = entry.get("crashed")
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {_cell(entry.get('finite'))} | "
                     f"{(crashed[:80] + '...') if crashed and len(crashed) > 80 else (crashed or '')} |")
    return lines


def format_markdown(result: dict) -> str:
    lines = ["# Stability suite", "", f"all finite: {_cell(result['all_finite'])}; cases with a crash: "
             f"{', '.join(result['any_crashed']) or 'none'}; total {result['seconds']['total']:.0f} s", ""]
    strata_of = {"offscreen": ("offscreen",), "occluded": ("occluded", "offscreen"), "tir": ("invalid",),
                 "tinted": ("offscreen",), "frosted": ("offscreen",), "gem": ("invalid",)}
    for name, case in result["cases"].items():
        lines += [f"## {name}", "", case.get("what", ""), ""]
        if case.get("crashed"):
            lines += [f"crashed: {case['crashed']}", ""]
            continue
        methods = case.get("methods", {})
        if name == "seeds":
            lines += ["| method | R.L1 mean | R.L1 std | L1 vs albedo mean | std | finite | crashed |",
                      "|---|---|---|---|---|---|---|"]
            for method, entry in methods.items():
                lines.append(f"| {method} | {_cell(entry['r_l1_mean'])} | {_cell(entry['r_l1_std'])} | "
                             f"{_cell(entry['albedo_l1_mean'])} | {_cell(entry['albedo_l1_std'])} | "
                             f"{_cell(entry['finite'])} | {'; '.join(entry['crashed'] or [])} |")
        elif name == "flicker":
            lines += ["| method | flicker vs albedo | L1 change vs albedo | flicker vs own reference | "
                      "L1 change vs own reference | pairs | finite | crashed |", "|---|---|---|---|---|---|---|---|"]
            for method, entry in methods.items():
                own = entry.get("own_reference") or {}
                lines.append(f"| {method} | {_cell(entry.get('flicker'))} | {_cell(entry.get('error_change'))} | "
                             f"{_cell(own.get('flicker'))} | {_cell(own.get('error_change'))} | "
                             f"{_cell(entry.get('pairs'))} | {_cell(entry.get('finite'))} | "
                             f"{entry.get('crashed') or ''} |")
        elif name in strata_of:
            lines += _method_table(methods, strata_of[name])
        else:  # cases with variants: one table per variant
            for variant, variant_methods in methods.items():
                lines += [f"**{variant}**", ""]
                if variant_methods.get("crashed") and len(variant_methods) <= 2:
                    lines += [f"crashed: {variant_methods['crashed']}", ""]
                    continue
                lines += _method_table(variant_methods, ("offscreen",) if name == "out_of_range" else ()) + [""]
        if "coverage" in case:
            lines += [f"frames outside the training ranges: {case['coverage']['outside_training_ranges']} of "
                      f"{case['coverage']['frames']}"]
        lines += [f"scoring: {case.get('seconds_scoring', 0):.0f} s", ""]
    lines += ["## Budgets", "", "```", json.dumps(result["budgets"], indent=1), "```", "",
              f"seconds: {json.dumps(result['seconds'])}", "",
              f"machine: {json.dumps(result['machine'])}", ""]
    if result["failures"]:
        lines += ["## Failures", ""] + [f"- {k}: {v[:300]}" for k, v in result["failures"].items()]
    return "\n".join(lines) + "\n"


def run(args) -> int:
    """The CLI's ``bench stability`` (args: work, out, steps)."""
    result = run_suite(getattr(args, "work", None), getattr(args, "out", "bench/results"),
                       getattr(args, "steps", None) or DEFAULT_STEPS)
    print(format_markdown(result))
    print(f"results: {Path(getattr(args, 'out', 'bench/results')) / RESULT_JSON}")
    return 0
