"""``agcnn download``: fetch the public ETH/UCY leave-one-out splits (as distributed with Social-STGCNN)."""

from __future__ import annotations

import io
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

from .data import SPLITS
from .files import OutputError, atomic_output

ARCHIVE_URL = "https://github.com/abduallahmohamed/Social-STGCNN/archive/refs/heads/master.zip"


class DownloadError(OSError):
    """The archive could not be fetched or read."""


def extract_splits(archive: zipfile.ZipFile, out: Path) -> Path:
    """Copy ``*/datasets/<split>/<phase>/*.txt`` members of the archive into ``out/<split>/<phase>/``.

    A file already there is left alone if it holds the same bytes; one with other contents, or a
    symlink, stops the extraction before anything is written.
    """
    members = {}
    for member in archive.namelist():
        parts = Path(member).parts
        if "datasets" not in parts or not member.endswith(".txt"):
            continue
        rel = parts[parts.index("datasets") + 1 :]
        if len(rel) == 3 and rel[0] in SPLITS and ".." not in rel:
            members[out.joinpath(*rel)] = archive.read(member)
    if not members:
        raise ValueError("the archive holds no datasets/<split>/<phase>/*.txt files")
    for target, payload in members.items():
        if target.is_symlink() or target.is_dir():
            raise OutputError(f"{target} is a symbolic link or a folder; refusing to write it")
        if target.exists() and target.read_bytes() != payload:
            raise OutputError(f"{target} exists with other contents; move it away or choose another --out")
    for target, payload in members.items():
        if not target.exists():
            with atomic_output(target) as tmp:
                tmp.write_bytes(payload)
    return out


def extract_archive(archive: Path, out: Path) -> Path:
    """Extract the splits from a Social-STGCNN zip downloaded by hand (offline machines)."""
    try:
        with zipfile.ZipFile(archive) as handle:
            return extract_splits(handle, out)
    except (zipfile.BadZipFile, FileNotFoundError, IsADirectoryError) as error:
        raise DownloadError(f"{archive}: not a readable zip archive ({error})") from None


def download_eth_ucy(out: Path, url: str = ARCHIVE_URL) -> Path:
    """Download the archive at ``url`` and extract the five splits into ``out``."""
    print(f"downloading {url} …", flush=True)
    try:
        with urllib.request.urlopen(url, timeout=120) as response:
            payload = response.read()
        archive = zipfile.ZipFile(io.BytesIO(payload))
    except (urllib.error.URLError, TimeoutError, ConnectionError) as error:
        reason = getattr(error, "reason", error)
        raise DownloadError(f"cannot fetch {url}: {reason}. Offline? Download that zip on another machine and run "
                            "'agcnn download --archive FILE'") from None
    except zipfile.BadZipFile:
        raise DownloadError(f"{url} did not return a zip archive") from None
    return extract_splits(archive, out)
