"""Output files: atomic writes, npz files at exactly the path named, and checks of
output paths before any work starts.

`check_file` and `check_dir` raise `OutputError` (a `ConfigError`, so the
command line reports it as `jaxadapt: error: ...` with exit 2) naming the
option, e.g. `--out: /tmp/x is a directory, not a file`.
"""

import hashlib
import io
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from .errors import OutputError


def _tmp_prefix(path: Path) -> str:
    return f".{path.name}."


def atomic_write(path, write):
    """Call `write(tmp_path)` then rename onto `path`: a reader never sees half a file,
    and the temporary file is removed on any failure (including in the rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the real suffix last, so that writers that infer a format from it (savefig) work
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_tmp_prefix(path), suffix=path.suffix)
    os.close(fd)
    stray = Path(tmp + ".npz")  # where np.savez(tmp) would write: the data-loss bug of issue 9
    try:
        write(tmp)
        if stray.exists():
            raise RuntimeError(f"writing {path} went to {stray}: np.savez appends .npz (use files.write_npz)")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as e:  # name the file meant, not the temporary one
        Path(tmp).unlink(missing_ok=True)
        stray.unlink(missing_ok=True)
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        stray.unlink(missing_ok=True)
        raise


def npz_bytes(arrays: dict) -> bytes:
    """The bytes of an .npz file holding `arrays`."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def write_bytes(path, data: bytes) -> str:
    """Write `data` atomically to exactly `path`; returns its sha256 (hex)."""
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
    return hashlib.sha256(data).hexdigest()


def rotate_write(latest: Path, previous: Path, blob: bytes) -> None:
    """`latest` := blob, atomically, the file it replaces kept as `previous`: at every
    moment at least one complete checkpoint exists (the tuning checkpoints)."""
    if latest.exists():
        os.replace(latest, previous)
    write_bytes(latest, blob)


def set_aside(path: Path, why: str) -> None:
    """Say that a checkpoint is damaged and rename it NAME.damaged: never rotated into
    the previous one, never read again."""
    print(f"jaxadapt: {path}: damaged, {why}; set aside as {path.name}.damaged", file=sys.stderr, flush=True)
    os.replace(path, path.with_name(f"{path.name}.damaged"))


def write_npz(path, arrays: dict) -> str:
    """An .npz file at exactly `path`, whatever its suffix (`np.savez` given a name
    would append ".npz"); written atomically. Returns its sha256."""
    return write_bytes(path, npz_bytes(arrays))


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def finite_rows(leaves, lead: int = 1) -> np.ndarray:
    """Whether every value of `leaves` is finite, per entry of their `lead` leading
    axes (saved times; or rollouts and saved times): the stopping step of a rollout
    that overflowed can save times that are not numbers, which are not data."""
    return np.all([np.isfinite(np.reshape(x, (*np.shape(x)[:lead], -1))).all(axis=-1) for x in leaves], axis=0)


def table_sha256(raw: dict) -> str:
    """sha256 of a parsed TOML table: what a file says, not how it is written (its
    comments, layout and key order), so that a resume survives an edit of a comment."""
    return hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest()


def remove_stale_temporaries(folder, pattern: str) -> list[Path]:
    """Delete what a killed `atomic_write` left in `folder`: hidden files
    `.NAME.XXXX...` matching `pattern` (e.g. ".*.npz.*")."""
    folder = Path(folder)
    gone = []
    if folder.is_dir():
        for p in folder.glob(pattern):
            if p.is_file():
                p.unlink(missing_ok=True)
                gone.append(p)
    return gone


def _writable(folder: Path, option: str, shown: Path) -> None:
    """Refuse unless a file can be created in the existing folder `folder`."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".jaxadapt-probe.", suffix=".tmp")
    except OSError as e:
        reason = "read-only file system" if e.errno == 30 else (e.strerror or str(e))
        raise OutputError(f"{option}: cannot write to {shown} ({reason} in {folder})") from None
    os.close(fd)
    os.unlink(probe)


def _existing_ancestor(path: Path) -> Path:
    p = path.absolute()
    while not p.exists():
        p = p.parent
    return p


def _check_parent(path: Path, option: str) -> None:
    anc = _existing_ancestor(path.parent)
    if not anc.is_dir():
        raise OutputError(f"{option}: cannot create {path}: {anc} is a file, not a directory")
    _writable(anc, option, path)


def _named(path, option: str) -> Path:
    if not str(path).strip():  # Path("") is the working directory
        raise OutputError(f"{option}: empty path; name the output")
    return Path(path)


def _os_errors_named(check):
    """`check(path, option, ...)` with an OS error on the path itself (a name too long
    for the file system) an `OutputError` naming the option."""

    def checked(path, option: str = "--out", *args, **kwargs):
        try:
            return check(path, option, *args, **kwargs)
        except OSError as e:
            shown = str(path) if len(str(path)) <= 80 else f"{str(path)[:77]}..."
            raise OutputError(f"{option}: cannot use {shown} ({e.strerror or e})") from None

    return checked


@_os_errors_named
def check_file(path, option: str = "--out", inputs=()) -> Path:
    """Refuse an output file path that is a directory, one of the command's
    `inputs`, or cannot be written."""
    path = _named(path, option)
    for given in inputs:
        if path.exists() and Path(given).exists() and os.path.samefile(path, given):
            raise OutputError(f"{option}: {path} is the input file {given}; name another output")
    if path.is_dir():
        raise OutputError(f"{option}: {path} is a directory, not a file; name the file to write")
    if path.exists() and not path.is_file():
        raise OutputError(f"{option}: {path} exists and is not a regular file")
    _check_parent(path, option)
    return path


@_os_errors_named
def check_dir(path, option: str = "--out", files=(), dirs=()) -> Path:
    """Refuse an output folder that is a file or cannot be written; inside it, the
    `files` it will hold must not be folders and the `dirs` must not be files."""
    path = _named(path, option)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{option}: {path} is a file, not a directory; name a folder")
    if path.is_dir():
        _writable(path, option, path)
    else:
        _check_parent(path, option)
    for name in files:
        if (path / name).is_dir():
            raise OutputError(f"{option}: {path / name} is a directory, but {name} is a file this command writes")
    for name in dirs:
        p = path / name
        if p.exists() and not p.is_dir():
            raise OutputError(f"{option}: {p} is a file, but {name} is a folder this command writes")
        if p.is_dir():
            _writable(p, option, p)
    return path
