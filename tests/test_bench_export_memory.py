"""bench export-memory's checks at small scale: an export killed by SIGKILL and resumed ends with the dataset
digest of an unbroken one (which two unbroken exports share), the digest sees one changed byte, and the
RSS verdict's arithmetic."""

import json
import shutil
import subprocess
import sys

import pytest

from ssnrb.bench import export_memory
from ssnrb.formats import contract
from ssnrb.formats.dataset_folder import dataset_digest, dataset_file_digests

FRAMES, RES, REFERENCE_SPP = 10, 16, 4  # frame 9 is a test frame: its reference beauty is part of the data


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "bunny.blend"
    subprocess.run([sys.executable, "-m", "ssnrb", "scene", "new", "--template", "bunny", "--out", str(path)],
                   check=True, capture_output=True, timeout=120)
    return path


def _command(blend, out, samples):
    return export_memory.child_command(blend, out, FRAMES, RES, samples, every=1, reference_spp=REFERENCE_SPP)


@pytest.fixture(scope="module")
def unbroken(blend, tmp_path_factory):
    root = tmp_path_factory.mktemp("unbroken")
    summary = export_memory.run_export(_command(blend, root / "data", root / "samples.jsonl"), "unbroken export")
    assert summary["rendered"] == FRAMES and summary["references"] == 1
    return root


def test_two_unbroken_exports_have_one_digest(blend, unbroken, tmp_path):
    export_memory.run_export(_command(blend, tmp_path / "again", tmp_path / "samples.jsonl"), "second export")
    assert dataset_digest(tmp_path / "again") == dataset_digest(unbroken / "data")
    samples = export_memory.read_samples(unbroken / "samples.jsonl")
    assert [s["frame"] for s in samples] == list(range(FRAMES + 1))  # frame 0: before the export
    assert all(s["peak_rss_mib"] >= s["rss_mib"] > 0 for s in samples)


def test_killed_and_resumed_export_has_the_unbroken_digest(blend, unbroken, tmp_path):
    data = tmp_path / "killed"
    command = _command(blend, data, tmp_path / "samples.jsonl")
    left = export_memory.kill_after(command, data, 4, timeout_s=120, after_s=0.05)
    assert 4 <= left["frames_on_disk"] < FRAMES, left
    # what a kill inside a manifest write leaves (bench export-memory's 1000-frame run met one): the resume
    # removes it under the manifest lock
    (data / ".dataset.json.killed0.tmp").write_text("{")
    resumed = export_memory.run_export(command, "resumed export")
    assert resumed["skipped"] == left["frames_on_disk"]
    assert resumed["rendered"] == FRAMES - left["frames_on_disk"]
    assert contract.done_frames(contract.read_manifest(data)) == list(range(FRAMES))
    assert not [p for p in data.rglob(".*") if p.name != ".dataset.lock"], "staging left behind"
    comparison = export_memory.compare_digests(unbroken / "data", data)
    assert comparison["equal"], comparison


def test_resume_marks_a_frame_written_just_before_the_kill(blend, unbroken, tmp_path):
    """A kill between a frame's rename into place and its manifest update leaves it on disk but "pending":
    the resumed export skips it and must still record it as done."""
    data = tmp_path / "window"
    shutil.copytree(unbroken / "data", data)
    manifest = json.loads((data / contract.MANIFEST_NAME).read_text())
    shutil.rmtree(contract.frame_dir(data, FRAMES - 1))
    for index in (FRAMES - 2, FRAMES - 1):
        manifest["frames"][str(index)]["status"] = "pending"
    contract.atomic_write_json(data / contract.MANIFEST_NAME, manifest)
    resumed = export_memory.run_export(_command(blend, data, tmp_path / "samples.jsonl"), "resumed export")
    assert (resumed["rendered"], resumed["skipped"]) == (1, FRAMES - 1)
    assert dataset_digest(data) == dataset_digest(unbroken / "data")


def test_digest_sees_one_byte_but_not_timings(unbroken, tmp_path):
    data = tmp_path / "copy"
    shutil.copytree(unbroken / "data", data)
    before = dataset_digest(data)
    meta_path = contract.frame_dir(data, 3) / contract.FRAME_META_FILE
    meta = json.loads(meta_path.read_text())
    meta["render_seconds"] = {"data": 123.0}
    contract.atomic_write_json(meta_path, meta)
    (data / "export.log").write_text("another run's log\n")
    assert dataset_digest(data) == before
    target = contract.frame_dir(data, 5) / contract.BEAUTY_FILE
    raw = bytearray(target.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    target.write_bytes(bytes(raw))
    assert dataset_digest(data) != before
    parts = dataset_file_digests(data)
    assert [n for n in parts if parts[n] != dataset_file_digests(unbroken / "data")[n]] == ["frames/000005/beauty.exr"]


def test_memory_verdict():
    samples = [{"frame": f, "rss_mib": rss, "peak_rss_mib": rss + 5} for f, rss in ((0, 50), (100, 200), (1000, 219))]
    verdict = export_memory.memory_verdict(samples, 100, 1000)
    assert verdict["rss_at_100"] == 200 and verdict["rss_at_1000"] == 219
    assert verdict["ratio"] == pytest.approx(1.095) and verdict["met"]
    assert not export_memory.memory_verdict(samples[:2] + [{"frame": 1000, "rss_mib": 221, "peak_rss_mib": 230}],
                                            100, 1000)["met"]
    with pytest.raises(ValueError, match="no memory sample"):
        export_memory.memory_verdict(samples, 100, 500)


def test_process_memory_reads_this_process():
    rss, peak = export_memory.process_memory_mib()
    assert 0 < rss <= peak
