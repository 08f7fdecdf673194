"""``agcnn download``: fetch the public ETH/UCY leave-one-out splits (as distributed with Social-STGCNN)."""

from __future__ import annotations

import io
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

from .data import PHASES, SPLITS
from .files import OutputError, atomic_output

ARCHIVE_URL = "https://github.com/abduallahmohamed/Social-STGCNN/archive/refs/heads/master.zip"


class DownloadError(OSError):
    """The archive could not be fetched or read."""


def _members(archive: zipfile.ZipFile, out: Path, anchors: Path | None) -> dict[Path, str]:
    """Target path → archive member: ``*/datasets/<split>/<phase>/*.txt`` into ``out/<split>/<phase>/``
    and, with ``anchors``, the official weights ``*/checkpoint/social-stgcnn-<split>/val_best.pth`` into
    ``anchors/<split>/val_best.pth`` (their ``args.pkl`` is a pickle and is not extracted)."""
    members = {}
    for member in archive.namelist():
        parts = Path(member).parts
        if ".." in parts:
            continue
        if "datasets" in parts and member.endswith(".txt"):
            rel = parts[parts.index("datasets") + 1 :]
            if len(rel) == 3 and rel[0] in SPLITS and rel[1] in PHASES:
                members[out.joinpath(*rel)] = member
        elif anchors is not None and len(parts) >= 3 and parts[-3] == "checkpoint" and parts[-1] == "val_best.pth":
            split = parts[-2].removeprefix("social-stgcnn-")
            if split in SPLITS:
                members[anchors / split / "val_best.pth"] = member
    if not any(target.suffix == ".txt" for target in members):
        raise ValueError(f"{archive.filename or 'the archive'} holds no datasets/<split>/<phase>/*.txt files "
                         f"(<split> one of {', '.join(SPLITS)}; <phase> one of {', '.join(PHASES)})")
    return members


def extract_splits(archive: zipfile.ZipFile, out: Path, anchors: Path | None = None) -> Path:
    """Copy the five splits (and, with ``anchors``, the official Social-STGCNN weights) out of the archive.

    A file already there is left alone if it holds the same bytes; one with other contents, or a
    symlink, stops the extraction before anything is written.
    """
    members = _members(archive, out, anchors)
    payloads = {target: archive.read(member) for target, member in members.items()}
    roots = [out] + ([anchors] if anchors is not None else [])
    for target, payload in payloads.items():
        if target.is_symlink() or target.is_dir():
            raise OutputError(f"{target} is a symbolic link or a folder; refusing to write it")
        root = next(r for r in roots if target.is_relative_to(r))
        if not target.parent.resolve().is_relative_to(root.resolve()):  # a linked sub-folder leads elsewhere
            raise OutputError(f"{target.parent} leads outside {root} (a symbolic link); refusing to write through it")
        if target.exists() and target.read_bytes() != payload:
            raise OutputError(f"{target} exists with other contents; move it away or choose another --out")
    for target, payload in payloads.items():
        if not target.exists():
            with atomic_output(target) as tmp:
                tmp.write_bytes(payload)
    return out


def extract_archive(archive: Path, out: Path, anchors: Path | None = None) -> Path:
    """Extract the splits (and anchors) from a Social-STGCNN zip downloaded by hand (offline machines)."""
    try:
        with zipfile.ZipFile(archive) as handle:
            return extract_splits(handle, out, anchors)
    except (zipfile.BadZipFile, FileNotFoundError, IsADirectoryError) as error:
        raise DownloadError(f"{archive}: not a readable zip archive ({error})") from None


def download_eth_ucy(out: Path, url: str = ARCHIVE_URL, anchors: Path | None = None) -> Path:
    """Download the archive at ``url`` and extract the five splits into ``out`` (and the anchors)."""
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
    return extract_splits(archive, out, anchors)
