"""Output files a command may write: never through a symlink, never over an input, never over an existing
file unless asked, and always atomically (a temporary file beside the target, renamed at the end)."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import stat
import tempfile
import zipfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path


class OutputError(ValueError):
    """An output path the command refuses to write; the message names it."""


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


PICKLE_START = b"\x80"  # the PROTO opcode that opens a pickle (protocol 2 or later): torch.save's old format


def written_by_torch_save(path: Path) -> bool:
    """Whether the file at ``path`` has the form ``torch.save`` writes: its zip archive, or a pickle of protocol 2
    or later (its first byte); what it holds is not read."""
    with open(path, "rb") as file:
        start = file.read(1)
    return start == PICKLE_START or zipfile.is_zipfile(path)


def check_outputs(paths: Iterable[Path], inputs: Iterable[Path] = (), force: bool = False,
                  checkpoints: Iterable[Path] = ()) -> None:
    """Refuse, before anything is written, any output that is a symlink, a folder, an input or inside an input
    folder, or another output of the same command, or exists (unless ``force``). Even with ``force``, a checkpoint
    (or another zip or pickle) is replaced only by an output listed in ``checkpoints``, one that writes a checkpoint
    (``export --out model.pt --force`` had written ONNX over a trained model)."""
    inputs = list(inputs)
    writes_checkpoint = {path.resolve() for path in checkpoints}
    seen: dict[Path, Path] = {}  # resolved → as given
    for path in paths:
        if path.is_symlink():
            raise OutputError(f"{path} is a symbolic link; refusing to write through it")
        if path.is_dir():
            raise OutputError(f"{path} is a directory")
        if any(_same(path, source) for source in inputs):
            raise OutputError(f"{path} is an input of this command; choose another output")
        folder = next((source for source in inputs if lies_inside(path, source)), None)
        if folder is not None:  # a log's metadata.yaml, a dataset's index.json
            raise OutputError(f"{path} lies inside the input {folder}; choose an output outside it")
        if path.resolve() in seen:
            raise OutputError(f"{path} is also this command's {seen[path.resolve()]}; give each output its own path")
        seen[path.resolve()] = path
        if path.exists() and not force:
            raise OutputError(f"{path} exists; pass --force to overwrite it")
        if path.exists() and path.resolve() not in writes_checkpoint and written_by_torch_save(path):
            raise OutputError(f"{path} holds a checkpoint (torch.save's zip or pickle) and this output is another kind "
                              "of file; refusing to replace it even with --force (choose another path)")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _holds(path: Path, kind: str) -> bool:
    """Whether the file at ``path`` is a ``kind`` ("json" text or a "png" image) file."""
    try:
        if kind == "png":
            with open(path, "rb") as file:
                return file.read(len(PNG_SIGNATURE)) == PNG_SIGNATURE
        json.loads(path.read_text(encoding="utf-8"))
        return True
    except (OSError, ValueError):
        return False


def check_result_file(path: Path, kind: str = "json") -> None:
    """Refuse, before any work, a results file (``--json``, a plot beside it) that is a symbolic link or a folder,
    or an existing file that is not of its ``kind`` ("json" or "png"): a result replaces an earlier result, never
    another kind of file (a checkpoint, a user's notes)."""
    if path.is_symlink():
        raise OutputError(f"{path} is a symbolic link; refusing to write through it")
    if path.is_dir():
        raise OutputError(f"{path} is a directory")
    if path.exists() and not _holds(path, kind):
        raise OutputError(f"{path} exists and is not a {kind.upper()} file (an earlier result); refusing to "
                          "replace it (choose another path)")


@contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path`` (same suffix, so writers that infer the format work) that replaces
    ``path`` only if the block succeeds; on failure it is removed and ``path`` is untouched."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix or ".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        if path.is_file() and not path.is_symlink():  # a replaced file keeps its mode (a private one stays so)
            os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
        else:
            mask = os.umask(0)
            os.umask(mask)
            os.chmod(tmp, 0o666 & ~mask)  # mkstemp's 0600 would make new outputs private
        yield tmp
        os.replace(tmp, path)  # renames the link itself should one appear meanwhile: never writes through it
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


MANIFEST = "agcnn-manifest.json"  # in every folder ``atomic_folder`` writes: the command and every path it wrote


def _folder_entries(folder: Path) -> set[str]:
    """Every file, link and folder under ``folder``, relative to it, the manifest itself left out."""
    return {str(p.relative_to(folder)) for p in folder.rglob("*")} - {MANIFEST}


def check_replaceable_folder(out: Path, command: str) -> None:
    """Refuse to replace ``out`` unless its manifest says ``command`` wrote it and lists everything in it."""
    if not out.is_dir() or out.is_symlink():
        raise OutputError(f"{out} exists and is not a folder this command wrote; refusing to replace it "
                          "(choose another output)")
    try:
        manifest = json.loads((out / MANIFEST).read_text(encoding="utf-8"))
        written_by, listed = manifest["written_by"], set(manifest["paths"])
    except (OSError, ValueError, KeyError, TypeError):
        raise OutputError(f"{out} exists and has no {MANIFEST} of an earlier `agcnn {command}` run; refusing to "
                          "replace it (choose another output, or remove it yourself)") from None
    if written_by != f"agcnn {command}":
        raise OutputError(f"{out} was written by `{written_by}`, not `agcnn {command}`; refusing to replace it")
    foreign = sorted(_folder_entries(out) - listed)
    if foreign:
        raise OutputError(f"{out} holds files `agcnn {command}` did not write ({', '.join(foreign[:5])}"
                          f"{', …' if len(foreign) > 5 else ''}); move them or choose another output")


def refuse_overlap(out: Path, inputs: Iterable[Path]) -> None:
    """Refuse an output folder that is, holds or sits inside one of the command's ``inputs``."""
    for source in inputs:
        if overlaps(out, source):
            raise OutputError(f"--out {out} overlaps the input {source}; choose an output folder outside it")


def check_output_folder(out: Path, inputs: Iterable[Path], force: bool, command: str) -> None:
    """Refuse, before any work, an output folder that overlaps an input, exists without ``force``, or is not an
    earlier output of ``command`` (``check_replaceable_folder``): what ``atomic_folder`` will accept."""
    refuse_overlap(out, inputs)
    if out.exists() and not force:
        raise OutputError(f"{out} exists; pass --force to replace it")
    if out.exists() or out.is_symlink():
        check_replaceable_folder(out, command)


@contextmanager
def atomic_folder(out: Path, command: str) -> Iterator[Path]:
    """A temporary folder beside ``out`` that replaces it only if the block succeeds; on failure it is removed
    and ``out`` is untouched. The folder gets a manifest (``MANIFEST``: the command and every path in it), and an
    existing ``out`` is replaced only if its manifest says ``command`` wrote it and lists everything in it: never
    a folder of the user's, nor one to which the user has added a file."""
    if out.exists() or out.is_symlink():
        check_replaceable_folder(out, command)
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield temporary
        manifest = {"written_by": f"agcnn {command}", "paths": sorted(_folder_entries(temporary))}
        (temporary / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        if out.exists():
            check_replaceable_folder(out, command)  # again: a file the user added while the command ran stays
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            out.rename(old / out.name)
            temporary.rename(out)
            shutil.rmtree(old)
        else:
            temporary.rename(out)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def lies_inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` lies inside the existing folder ``folder`` (after resolving links)."""
    return folder.is_dir() and path.resolve().is_relative_to(folder.resolve())


def overlaps(a: Path, b: Path) -> bool:
    """Whether one of the two folders equals or contains the other (after resolving links)."""
    a, b = a.resolve(), b.resolve()
    return a == b or a.is_relative_to(b) or b.is_relative_to(a)


@contextmanager
def run_lock(folder: Path) -> Iterator[None]:
    """Hold ``folder/train.lock`` while a training writes the run folder: a second training of the same folder is
    refused instead of resuming from, and overwriting, the files of the first. The lock is the kernel's (``flock``)
    on that file, so it ends with its process, however that process ends: a killed run's folder can be resumed.
    The file names the holder (process id and host) for the refusal's message, and is removed on release. The
    folder is created if needed, and removed again if the run left it empty (it failed before writing anything)."""
    lock, mine = folder / "train.lock", f"{os.getpid()} {os.uname().nodename}".encode()
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    while True:
        try:  # never through a link: the lock is truncated and written, which would overwrite the link's target
            descriptor = os.open(lock, os.O_CREAT | os.O_RDWR | os.O_NOFOLLOW, 0o644)
        except OSError as error:
            if error.errno not in (errno.ELOOP, errno.EISDIR):
                raise
            raise OutputError(f"{lock} is a symbolic link or a folder, not agcnn's lock file: remove it, or give this "
                              "run another --out") from None
        status = os.fstat(descriptor)
        if not stat.S_ISREG(status.st_mode) or status.st_nlink > 1:  # a hard link's other name is someone's file
            os.close(descriptor)
            raise OutputError(f"{lock} is not agcnn's lock file (not a regular file, or a hard link to another): "
                              "remove it, or give this run another --out")
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.read(descriptor, 256).decode(errors="replace").strip() or "unknown"
            os.close(descriptor)
            raise OutputError(f"{folder} is being trained by another agcnn train (process {owner.replace(' ', ' on ')}, "
                              f"{lock}): wait for it, or give this run another --out") from None
        try:
            current = os.stat(lock).st_ino == os.fstat(descriptor).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(descriptor)  # its holder removed it between our open and our lock: lock the new one
    try:
        os.ftruncate(descriptor, 0)
        os.write(descriptor, mine)
        yield
    finally:
        try:  # still holding it: a waiting process then locks a fresh file; only our own file, should the name
            if os.stat(lock, follow_symlinks=False).st_ino == os.fstat(descriptor).st_ino:  # now be another
                lock.unlink()
        except FileNotFoundError:
            pass
        os.close(descriptor)
        if created and not any(folder.iterdir()):  # a run that failed before writing anything leaves no folder
            folder.rmdir()
