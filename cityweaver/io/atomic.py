"""Write-then-rename output files, so a failed run never leaves a truncated file behind.

The rename is only safe onto a regular file (renaming over ``/dev/full`` would delete the
device node). A character device or a FIFO at the target (``-o /dev/null``, a named pipe) is
written directly, like stdout, with no temp file and nothing to roll back; a directory, a block
device or a socket is refused; a symlink is written through (the file it points to is
replaced, the link stays). A run killed with SIGKILL can leave a hidden
``.NAME.XXXXXXXX.part`` file beside the target; such files may be deleted.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from cityweaver.errors import InputError

# errors of writing itself (not of reading an input inside the with-block, which name a file)
STDOUT_ERRORS = (errno.ENOSPC, errno.EFBIG, errno.EIO, errno.EDQUOT)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def output_path(target: str | os.PathLike) -> Path:
    """The file ``target`` names (through a symlink): a regular file, a new one, a character
    device or a FIFO; an InputError naming ``target`` where it is a directory, a block device
    or a socket."""
    path = Path(os.path.realpath(target))
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return path
    except OSError as e:
        raise InputError(f"cannot write the output ({e.strerror})", str(target)) from None
    if stat.S_ISDIR(mode):
        raise InputError("the output is a directory, not a file", str(target))
    if not (stat.S_ISREG(mode) or _is_stream(mode)):
        raise InputError("the output is a block device or a socket; write to a file, or to "
                         "stdout with -o -", str(target))
    return path


def _is_stream(mode: int) -> bool:
    """A character device or FIFO: written in place, as stdout is (a rename would replace
    the node itself)."""
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


@contextlib.contextmanager
def _stream_output(path: Path, target: str, mode: str) -> Iterator[IO]:
    """Write straight into a device or FIFO; an error of the write names ``target``."""
    encoding = None if "b" in mode else "utf-8"
    try:
        fh = open(path, mode, encoding=encoding)  # noqa: SIM115 - closed below
    except OSError as e:
        raise InputError(f"cannot write the output ({e.strerror})", target) from None
    try:
        yield fh
        fh.flush()
    except OSError as e:
        if e.filename is not None or e.errno not in STDOUT_ERRORS:
            raise
        raise InputError(f"cannot write the output ({e.strerror})", target) from None
    finally:
        with contextlib.suppress(OSError):
            fh.close()


def refuse_input_as_output(inputs: Iterable[str | os.PathLike | None],
                           outputs: Iterable[str | os.PathLike | None]) -> None:
    """An InputError when an output file is one of the inputs (same inode): writing it would
    destroy the input before it is read."""
    ins = [Path(p) for p in inputs if p is not None and str(p) != "-"]
    for out in outputs:
        if out is None or str(out) == "-" or not Path(out).exists():
            continue
        for src in ins:
            with contextlib.suppress(OSError):
                if src.is_file() and os.path.samefile(src, out):
                    raise InputError(f"the output is the input file {src}: choose another "
                                     "output", str(out))


@contextlib.contextmanager
def atomic_output(target: str | os.PathLike | None, mode: str = "w") -> Iterator[IO]:
    """Yield a file to write; on success it replaces ``target``, on any exception it vanishes.

    ``target`` of ``None`` or ``"-"`` means stdout (text) / stdout's buffer (binary), which is
    not closed and cannot be rolled back.
    """
    if target is None or str(target) == "-":
        stream = sys.stdout.buffer if "b" in mode else sys.stdout
        try:
            yield stream
            stream.flush()
        except OSError as e:  # a full disk or device behind stdout: say it was stdout
            if e.filename is not None or e.errno not in STDOUT_ERRORS:
                raise
            raise InputError(f"cannot write the output ({e.strerror})", "stdout") from None
        return
    path = output_path(target)
    if path.exists() and _is_stream(path.stat().st_mode):
        with _stream_output(path, str(target), mode) as fh:
            yield fh
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as e:  # name the user's path, not our temp file
        raise InputError(f"cannot write the output ({e.strerror or e})", str(target)) from None
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
        encoding = None if "b" in mode else "utf-8"
        with os.fdopen(fd, mode, encoding=encoding) as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike | None, suffix: str = "") -> Iterator[Path]:
    """Yield a fresh temporary path (ending in ``suffix``) for a library that writes files by
    name (GDAL, …); on success it replaces ``target``, on any exception it vanishes.

    ``target`` of ``None`` or ``"-"``: the finished file is copied to stdout's buffer; a
    character device or FIFO at ``target`` gets it copied in the same way (a rename would
    replace the node).
    """
    to_stdout = target is None or str(target) == "-"
    path = None if to_stdout else output_path(target)  # type: ignore[arg-type]
    streamed = path is not None and path.exists() and _is_stream(path.stat().st_mode)
    folder = Path(tempfile.gettempdir()) if path is None else path.parent
    name = "stdout" if path is None else path.name
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp_dir = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".part", dir=folder))
    except OSError as e:
        raise InputError(f"cannot write the output ({e.strerror or e})", str(target)) from None
    tmp = tmp_dir / f"{name if path is None else path.stem}{suffix}"
    try:
        yield tmp
        if path is None or streamed:
            with open(tmp, "rb") as fh, atomic_output(target, "wb") as out:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    out.write(block)
        else:
            os.chmod(tmp, 0o666 & ~_umask())
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)  # with whatever else the library left there
