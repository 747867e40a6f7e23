"""Every repository path named in a tracked .py, .md or .toml file exists, so a reader who follows one finds it.

A path is a run of folder names under one of the project's top-level folders, as in
``ssnrb_addon/preview.py``, ``ml/eval`` or ``ml/models.TEXTURE_METHODS`` (a module and a name in it).
It resolves when it is a file or folder, a module (``.py``), a result stem (``bench/results/table1`` for
``table1.json``), or a module followed by ``.name``. Folders the tools create at run time are exempt.
"""

import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOP_FOLDERS = ("ssnrb_addon", "ml", "formats", "image_space", "bench", "tests", "operators", "panels", "docs")
GENERATED = ("bench/work", "dist", "wheels")  # made by the benches and `ssnrb package`, never committed
SELF = "tests/test_repository_paths.py"
PATH = re.compile(r"(?<![\w./-])((?:" + "|".join(TOP_FOLDERS) + r")/[\w./-]*\w)")


def _resolves(path: str) -> bool:
    if path.startswith(GENERATED):
        return True
    candidate = REPO / path
    if candidate.exists() or candidate.with_name(candidate.name + ".py").exists():
        return True
    if any(candidate.parent.glob(candidate.name + ".*")):  # a result stem, e.g. bench/results/pareto
        return True
    folder, _, last = path.rpartition("/")
    module = last.split(".", 1)[0]  # ml/models.TEXTURE_METHODS, formats/camera.py.attr
    base = REPO / folder / module
    return base.is_dir() or base.with_name(module + ".py").is_file()


def stale_paths(root: Path = REPO) -> list[str]:
    """'file:line: path' for every named repository path that does not resolve."""
    files = subprocess.run(["git", "ls-files", "*.py", "*.md", "*.toml"], cwd=root, capture_output=True, text=True,
                           check=True).stdout.split()
    found = []
    for name in files:
        if name == SELF:  # its own examples of stale paths
            continue
        text = (root / name).read_text(encoding="utf-8")
        for match in PATH.finditer(text):
            path = match.group(1).rstrip(".")
            if not _resolves(path):
                found.append(f"{name}:{text.count(chr(10), 0, match.start()) + 1}: {path}")
    return found


def test_every_named_repository_path_exists():
    stale = stale_paths()
    assert not stale, "paths that no longer exist:\n" + "\n".join(stale)


def test_the_check_finds_a_planted_stale_path(tmp_path):
    """The same scan over a copy of one file with a path that never existed."""
    planted = "/".join(("ml", "no_such_module.py"))  # spelled in parts, so no scan of this file reads a path
    assert not _resolves(planted) and not _resolves("/".join(("ssnrb_addon", "numpy_twin.helper")))
    assert _resolves("ml/models.TEXTURE_METHODS") and _resolves("bench/results/pareto") and _resolves("ml/eval")
    old = "/".join(("ml", "analytic.py"))
    assert PATH.findall(f"see {old} and `formats/frames.py`.") == [old, "formats/frames.py"]
