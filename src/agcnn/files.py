"""Output files a command may write: never through a symlink, never over an input, never over an existing
file unless asked, and always atomically (a temporary file beside the target, renamed at the end)."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path


class OutputError(ValueError):
    """An output path the command refuses to write; the message names it."""


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(paths: Iterable[Path], inputs: Iterable[Path] = (), force: bool = False) -> None:
    """Refuse, before anything is written, any output that is a symlink, a folder or an input, or exists
    (unless ``force``)."""
    inputs = list(inputs)
    for path in paths:
        if path.is_symlink():
            raise OutputError(f"{path} is a symbolic link; refusing to write through it")
        if path.is_dir():
            raise OutputError(f"{path} is a directory")
        if any(_same(path, source) for source in inputs):
            raise OutputError(f"{path} is an input of this command; choose another output")
        if path.exists() and not force:
            raise OutputError(f"{path} exists; pass --force to overwrite it")


@contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path`` (same suffix, so writers that infer the format work) that replaces
    ``path`` only if the block succeeds; on failure it is removed and ``path`` is untouched."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix or ".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp's 0600 would make outputs private
        yield tmp
        os.replace(tmp, path)  # renames the link itself should one appear meanwhile: never writes through it
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_folder(out: Path, ours: Callable[[Path], bool]) -> Iterator[Path]:
    """A temporary folder beside ``out`` that replaces it only if the block succeeds; on failure it is removed
    and ``out`` is untouched. An existing ``out`` is replaced only if ``ours`` recognises it as the output of
    an earlier run of the same command (its own marker file): never a folder of the user's."""
    if out.exists() and not (out.is_dir() and not out.is_symlink() and ours(out)):
        raise OutputError(f"{out} exists and is not the output of an earlier run of this command; "
                          "refusing to replace it (choose another output)")
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield temporary
        if out.exists():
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


def overlaps(a: Path, b: Path) -> bool:
    """Whether one of the two folders equals or contains the other (after resolving links)."""
    a, b = a.resolve(), b.resolve()
    return a == b or a.is_relative_to(b) or b.is_relative_to(a)
