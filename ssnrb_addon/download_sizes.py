"""What a pip install would download, with each file's size as the index's file host reports it.

Run as a script by Set up trainer, in the new venv's Python (standard library only, so it
runs before anything is installed), on the report of ``pip install --dry-run --report``:

    python download_sizes.py PIP_REPORT.json PLAN.json

PLAN.json: {"files": [{name, version, file, url, size}]}, size in bytes or null where the
host gave none. A local file's size is read from the disk; a remote one's from a HEAD request.
"""

from __future__ import annotations

import json
import os
import ssl
import sys
import urllib.parse
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def _ssl_context() -> ssl.SSLContext:
    """pip's own certificate bundle where one is configured (a company proxy's), else the system's."""
    bundle = os.environ.get("PIP_CERT") or os.environ.get("SSL_CERT_FILE")
    return ssl.create_default_context(cafile=bundle) if bundle and Path(bundle).is_file() else \
        ssl.create_default_context()


def file_size(url: str, timeout: float = 30.0) -> int | None:
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme == "file":
        try:
            return os.path.getsize(urllib.request.url2pathname(parsed.path))
        except OSError:
            return None
    request = urllib.request.Request(url.split("#")[0], method="HEAD")
    try:
        with urllib.request.urlopen(request, timeout=timeout, context=_ssl_context()) as response:
            length = response.headers.get("Content-Length")
    except (OSError, ValueError):
        return None
    return int(length) if length and length.isdigit() else None


def planned_files(report: dict) -> list[dict]:
    items = report.get("install", [])
    urls = [item["download_info"]["url"] for item in items]
    with ThreadPoolExecutor(max_workers=8) as pool:
        sizes = list(pool.map(file_size, urls))
    return [{"name": item["metadata"]["name"], "version": item["metadata"]["version"],
             "file": urllib.parse.unquote(url.split("#")[0].rsplit("/", 1)[-1]), "url": url.split("#")[0],
             "size": size} for item, url, size in zip(items, urls, sizes)]


def main(argv: list[str]) -> int:
    report_path, plan_path = (Path(argument) for argument in argv)
    plan = {"files": planned_files(json.loads(report_path.read_text()))}
    scratch = plan_path.with_name(plan_path.name + ".tmp")
    scratch.write_text(json.dumps(plan, indent=1))
    os.replace(scratch, plan_path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
