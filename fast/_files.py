"""Files: the one atomic writer, the one file-reading wrapper, and output folders written whole.

Every file `fast` writes goes through `write_atomic` (or `save_torch` / `write_npz`, built on it):
the bytes go to a hidden temporary file beside the target (``.<name>.tmp-<pid>-<token>``), renamed
over the target once complete. A failure (a full disk, a read-only folder) removes the temporary
file and raises `WriteError`, an `OSError` whose message names the target; a process killed
mid-write leaves the target as it was plus, at worst, a temporary file whose process is gone, which
`remove_stale_temporaries` deletes (the run folder and the output folders call it before writing).

Every file `fast` reads is decoded inside `reading(path, what)`: whatever the decoder raises for a
missing, truncated or foreign file (``BadZipFile``, ``png.FormatError``, ``EOFError``, ...) becomes a
`FileError`, a `ValueError` naming the file and what it was meant to be.

`output_folder` is the rule for folders of results (``fast.data.synthetic``, ``fast.data.sequences``,
``fast.data.prepare_kitti``, ``fast.reconstruct``): a folder is written whole or not at all. The
outputs go to a fresh hidden sibling folder renamed into place when complete; an existing non-empty
folder is refused before any work unless ``overwrite``, which replaces it only once the new one is
complete. Old and new files never mix, and a failed run leaves the folder as it was.
"""
from __future__ import annotations

import contextlib
import io
import os
import re
import secrets
import shutil
from pathlib import Path
from collections.abc import Callable, Iterator

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)-(?P<pid>\d+)-[0-9a-f]+$")


class FileError(ValueError):
    """A file or folder that cannot be read or used as asked; the message names it (`path`)."""

    def __init__(self, path, message: str):
        super().__init__(message)
        self.path = Path(path)


class WriteError(OSError):
    """Writing `path` failed (full disk, no permission, ...); nothing was left half-written."""

    def __init__(self, path, reason: str, errno: int | None = None):
        super().__init__(errno, reason)
        self.path = Path(path)
        self.reason = reason

    def __str__(self) -> str:
        return f"cannot write {self.path}: {self.reason}"


def _reason(exc: BaseException) -> str:
    """A one-line reason: the exception's class and the first line of its message (at most 200 characters)."""
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
    else:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        name = type(exc).__name__
        text = text if text.startswith(name) else f"{name}: {text}" if text else name
    return text if len(text) <= 200 else text[:197] + "..."


def _temp_name(path: Path, kind: str = "tmp") -> Path:
    return path.with_name(f".{path.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}")


def pid_alive(pid: int) -> bool:
    """Whether a process `pid` exists on this machine (one we may not signal counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def remove_stale_temporaries(folder, include_own: bool = False) -> list[Path]:
    """Delete the temporary files and folders (`write_atomic`'s, `output_folder`'s) in `folder`
    whose process is gone (and, with `include_own`, this process's own: a caller that holds the
    folder's lock knows nothing of its own is being written there). Returns what was removed."""
    folder = Path(folder)
    removed = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP.match(entry.name)
        if not m:
            continue
        pid = int(m.group("pid"))
        if pid_alive(pid) and not (include_own and pid == os.getpid()):
            continue
        with contextlib.suppress(OSError):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
    return removed


# ----------------------------------------------------------------------------------------------
# writing


def write_atomic(path, data: bytes | str | Callable[[io.BufferedWriter], object]) -> Path:
    """Write `data` (bytes, text as UTF-8, or a function writing to a binary file) to `path`
    atomically: a temporary file beside it, renamed over it when complete. On any failure the
    temporary file is removed and `path` is left as it was; an `OSError` becomes `WriteError`
    naming `path`. Returns `path`."""
    path = Path(path)
    tmp = _temp_name(path)
    try:
        with open(tmp, "xb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise WriteError(path, _reason(exc), exc.errno) from exc
        raise
    return path


def save_torch(obj, path) -> Path:
    """`torch.save(obj)` through `write_atomic` (serialised in memory first, so a full disk is a
    `WriteError` naming `path`, not torch's ``basic_ios::clear``)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return write_atomic(path, buf.getbuffer())


def write_npz(path, arrays: dict, compress: bool = True) -> Path:
    """An ``.npz`` of `arrays` through `write_atomic`, with fixed zip timestamps, so identical arrays
    give byte-identical files; nothing is pickled."""
    import zipfile

    import numpy as np

    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for key, arr in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
    return write_atomic(path, buf.getbuffer())


# ----------------------------------------------------------------------------------------------
# reading


@contextlib.contextmanager
def reading(path, what: str = "file") -> Iterator[Path]:
    """Decode `path` inside this block: a missing file, or anything the decoder raises for a
    truncated or foreign one, becomes a `FileError` ("<path>: not a readable <what> (...)",
    "<what> <path> does not exist"). A `FileError` raised
    inside passes unchanged. Keep the block to the decoding itself."""
    path = Path(path)
    try:
        yield path
    except FileError:
        raise
    except (MemoryError, RecursionError):
        raise
    except FileNotFoundError:
        raise FileError(path, f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise FileError(path, f"{what} {path} is a folder, not a file") from None
    except Exception as exc:  # noqa: BLE001 - every decoder's own error type is a bad file here
        raise FileError(path, f"{path}: not a readable {what} ({_reason(exc)}; truncated, or another kind of file?)") from exc


def read_bytes(path, what: str = "file") -> bytes:
    """The bytes of `path`, or a `FileError` naming it."""
    with reading(path, what) as p:
        return p.read_bytes()


# ----------------------------------------------------------------------------------------------
# output folders


def check_output_folder(path, overwrite: bool = False, what: str = "output folder") -> Path:
    """`output_folder`'s refusal, alone (to refuse before any work): `path` must not be a file, and
    must be absent or empty unless `overwrite`."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FileError(path, f"{what} {path} is a file, not a folder")
    if path.is_dir() and not overwrite:
        try:
            entries = sorted(e.name for e in path.iterdir())
        except OSError as exc:
            raise FileError(path, f"{what} {path} cannot be listed ({_reason(exc)})") from None
        if entries:
            raise FileError(path, f"{what} {path} is not empty ({len(entries)} entries, e.g. {entries[0]}): "
                                  f"pass --overwrite to replace it, or choose another folder")
    return path


@contextlib.contextmanager
def output_folder(path, overwrite: bool = False, what: str = "output folder") -> Iterator[Path]:
    """Yield a fresh hidden folder beside `path` to write into; when the block completes it becomes
    `path` (replacing a non-empty one only with `overwrite`); when it fails it is deleted and `path`
    is left as it was. Refuses up front a file, or a non-empty folder without `overwrite`
    (`FileError`); a parent that cannot be written is a `WriteError`."""
    path = check_output_folder(path, overwrite, what)
    parent = path.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WriteError(parent, _reason(exc), exc.errno) from None
    remove_stale_temporaries(parent)
    tmp = _temp_name(path.absolute())
    try:
        tmp.mkdir()
    except OSError as exc:
        raise WriteError(path, _reason(exc), exc.errno) from None
    try:
        yield tmp
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):  # name the file as it would have been, not its temporary folder
            failed = exc.path if isinstance(exc, WriteError) else Path(exc.filename) if exc.filename else None
            if failed is not None and failed.is_relative_to(tmp):
                raise WriteError(path / failed.relative_to(tmp), exc.reason if isinstance(exc, WriteError)
                                 else _reason(exc), exc.errno) from exc
        raise
    try:
        check_output_folder(path, overwrite, what)  # nothing appeared there meanwhile
        if path.is_dir() and any(path.iterdir()):
            old = _temp_name(path.absolute(), "old")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)  # over an empty folder, or where there was none
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise WriteError(path, _reason(exc), exc.errno) from exc
        raise
