"""``agcnn download``: fetch the public ETH/UCY leave-one-out splits (as distributed with Social-STGCNN)."""

from __future__ import annotations

import io
import shutil
import urllib.request
import zipfile
from pathlib import Path

from .data import SPLITS

ARCHIVE_URL = "https://github.com/abduallahmohamed/Social-STGCNN/archive/refs/heads/master.zip"


def extract_splits(archive: zipfile.ZipFile, out: Path) -> Path:
    """Copy ``*/datasets/<split>/<phase>/*.txt`` members of the archive into ``out/<split>/<phase>/``."""
    written = 0
    for member in archive.namelist():
        parts = Path(member).parts
        if "datasets" not in parts or not member.endswith(".txt"):
            continue
        rel = parts[parts.index("datasets") + 1 :]
        if len(rel) != 3 or rel[0] not in SPLITS:
            continue
        target = out.joinpath(*rel)
        target.parent.mkdir(parents=True, exist_ok=True)
        with archive.open(member) as src, open(target, "wb") as dst:
            shutil.copyfileobj(src, dst)
        written += 1
    if written == 0:
        raise ValueError("the archive holds no datasets/<split>/<phase>/*.txt files")
    return out


def download_eth_ucy(out: Path, url: str = ARCHIVE_URL) -> Path:
    """Download the archive at ``url`` and extract the five splits into ``out``."""
    print(f"downloading {url} …", flush=True)
    with urllib.request.urlopen(url, timeout=120) as response:
        payload = response.read()
    return extract_splits(zipfile.ZipFile(io.BytesIO(payload)), out)
