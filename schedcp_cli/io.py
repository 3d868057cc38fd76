"""Atomic artifact writes, stale temporaries and provenance hashing.

Every artifact is written to a temporary sibling and renamed into place (``os.replace`` is atomic on POSIX), so a killed
process leaves either the previous artifact or none, never a half-written one. A temporary's name carries the host and
process that writes it (``.<name>.<host>-<pid>.<random>.tmp``), so that one left behind by a killed run is recognised
as stale (:func:`remove_stale_temporaries`) while one a live run is writing is left alone; a file not named so (a
user's own ``.notes.tmp``), or anything inside ``raw/``, is never taken for one. A full disk while writing
is a one-line :class:`~schedcp_cli.errors.CacheError` naming the artifact.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import hashlib
import io
import json
import math
import os
import re
import shutil
import socket
import tempfile
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any

from . import __version__
from .errors import CacheError, DataError, SchedcpError

STALE_FOREIGN_S = 24 * 3600  # a temporary of another host (a shared cache) is stale only after a day


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:40] or "host"


def _tmp_prefix(path: Path) -> str:
    return f".{path.name}.{_host()}-{os.getpid()}."


LOW_SPACE_BYTES = 1 << 20  # a write that failed with less than this free on its device failed for want of space


def is_disk_full(exc: BaseException, where: str | os.PathLike | None = None) -> bool:
    """The device is full: an OSError with errno ENOSPC / EDQUOT or HDF5's message of it; or, for a write into
    ``where`` that failed some other way (numpy's short write, torch's zip writer), less than 1 MiB left there."""
    if isinstance(exc, OSError):
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        text = str(exc)
        if "No space left on device" in text or "errno = 28" in text or "Disk quota exceeded" in text:
            return True
    if where is not None and isinstance(exc, (OSError, RuntimeError)):
        try:
            return shutil.disk_usage(where).free < LOW_SPACE_BYTES
        except OSError:
            return False
    return False


def file_size_limit() -> int | None:
    """This process's file-size limit in bytes (``ulimit -f``), or None when there is none."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    except (ImportError, OSError, ValueError):
        return None
    return None if soft == resource.RLIM_INFINITY or soft < 0 else int(soft)


def hit_file_size_limit(exc: BaseException, written: str | os.PathLike | None = None) -> bool:
    """A write failed on the file-size limit: EFBIG, or (for writers that do not say why, torch's zip writer) the
    file ``written`` has reached the limit."""
    if isinstance(exc, OSError) and exc.errno == errno.EFBIG:
        return True
    limit = file_size_limit()
    if limit is None or written is None or not isinstance(exc, (OSError, RuntimeError)):
        return False
    try:
        return os.path.getsize(written) >= limit - LOW_SPACE_BYTES
    except OSError:
        return False


def file_size_error(path: Path) -> CacheError:
    limit = file_size_limit()
    shown = f" of {limit / 2**20:.1f} MiB" if limit is not None else ""
    return CacheError(f"{path}: the file-size limit{shown} (ulimit -f) stopped writing it (nothing half-written was "
                      "kept)", hint="raise the limit (ulimit -f unlimited) and rerun the command")


def disk_full_error(path: Path) -> CacheError:
    return CacheError(f"{path}: no space left on device while writing it (nothing half-written was kept)",
                      hint="free some disk space and rerun the command")


def check_free_space(path: str | os.PathLike, need_bytes: float) -> None:
    """Raise a one-line CacheError when the device that will hold ``path`` has less than ``need_bytes`` free. Large
    writers call it before they start and as they go: HDF5 does not recover from a full disk (it can crash the
    process while closing the file), so a writer stops while there is still room to close it cleanly."""
    folder = Path(path).parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    limit = file_size_limit()
    if limit is not None:
        try:
            size = os.path.getsize(path)
        except OSError:
            size = 0
        if size + need_bytes > limit:  # HDF5 does not recover from EFBIG either: stop while the file can close
            raise file_size_error(artifact_of(path))
    if free < need_bytes:
        path = artifact_of(path)
        raise CacheError(f"{path}: no space left on device for it ({free / 2**20:.0f} MiB free, about "
                         f"{need_bytes / 2**20:.0f} MiB needed; nothing half-written was kept)",
                         hint="free some disk space and rerun the command")


HEADROOM_BYTES = 16 << 20  # what a large HDF5 writer keeps free while writing, to close the file cleanly


_dataset_folders: list[Path] = []  # the dataset folders whose locks this process holds (absolute, not resolved)


@contextlib.contextmanager
def writing_in(folder: str | os.PathLike) -> Iterator[None]:
    """While the block runs, every write under ``folder`` (:func:`atomic_path`, :func:`atomic_dir`) refuses a path
    that passes through a symbolic link below it (:func:`check_no_links`). A stage's lock does this for its dataset
    folder."""
    _dataset_folders.append(Path(os.path.abspath(folder)))
    try:
        yield
    finally:
        _dataset_folders.pop()


def check_no_links(path: str | os.PathLike, base: str | os.PathLike | None = None) -> Path:
    """``path``, after checking that neither it nor any folder between ``base`` and it is a symbolic link (so that
    nothing is written or embedded from outside ``base``): a one-line :class:`CacheError` naming the link otherwise.
    Without ``base``, the innermost dataset folder of :func:`writing_in` that holds ``path`` (none: no check). The
    dataset folder itself may be a link (a cache kept on another disk)."""
    p = Path(os.path.abspath(path))
    bases = [Path(os.path.abspath(base))] if base is not None else list(_dataset_folders)
    inside = [b for b in bases if p == b or b in p.parents]
    if not inside:
        return Path(path)
    b = max(inside, key=lambda x: len(x.parts))
    cur = b
    for part in p.relative_to(b).parts:
        cur = cur / part
        if cur.is_symlink():
            raise CacheError(f"{cur}: a symbolic link inside the cache folder {b}; schedcp does not write or embed "
                             "through links (it could reach a file outside the cache)",
                             hint="replace the link by a real file or folder, or remove it")
    return Path(path)


# the files of one multi-file commit (:func:`committed_together`): (temporary, final path) in the order written
_PENDING: contextvars.ContextVar[list[tuple[Path, Path]] | None] = contextvars.ContextVar("schedcp_pending",
                                                                                         default=None)


@contextlib.contextmanager
def committed_together() -> Iterator[None]:
    """A multi-file stage's artifacts replaced together or not at all: every :func:`atomic_path` that completes in
    the block keeps its temporary until the whole block has succeeded, then all are renamed into place in the order
    they were written (the record that marks the stage done last, if it was written last); if the block fails, every
    temporary is removed and the previous artifacts stay as they were. Nested blocks commit with the outermost. While
    the block runs, :func:`written` gives the path a file's new content can be read from."""
    if _PENDING.get() is not None:
        yield
        return
    pending: list[tuple[Path, Path]] = []
    token = _PENDING.set(pending)
    try:
        yield
    except BaseException:
        for tmp, _ in pending:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        raise
    finally:
        _PENDING.reset(token)
    for tmp, final in pending:
        os.replace(tmp, final)


def written(path: str | os.PathLike) -> Path:
    """Where the content just written for ``path`` is: its temporary while a :func:`committed_together` block is
    still open, else ``path``."""
    path = Path(path)
    for tmp, final in reversed(_PENDING.get() or []):
        if final == path:
            return tmp
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path`` (inside
    :func:`committed_together`: when the whole block has succeeded), on failure delete it."""
    path = Path(path)
    check_no_links(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path), suffix=".tmp", dir=path.parent)
    except OSError as exc:
        if is_disk_full(exc, path.parent if path.parent.exists() else None):
            raise disk_full_error(path) from None
        raise
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; artifacts get the usual permissions
        pending = _PENDING.get()
        if pending is None:
            os.replace(tmp_path, path)
        else:
            pending.append((tmp_path, path))
    except BaseException as exc:
        full = is_disk_full(exc, path.parent)  # before the temporary is removed (which frees its space)
        too_big = hit_file_size_limit(exc, tmp_path)
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if too_big:
            raise file_size_error(path) from None
        if full:
            raise disk_full_error(path) from None
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary directory beside ``path``; on success swap it into place (old copy removed afterwards)."""
    path = Path(path)
    check_no_links(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=_tmp_prefix(path), suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; artifacts get the usual permissions
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=_tmp_prefix(path), suffix=".old", dir=path.parent))
            os.rmdir(old)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as exc:
        full = is_disk_full(exc, path.parent)  # before the temporary is removed (which frees its space)
        shutil.rmtree(tmp, ignore_errors=True)
        if hit_file_size_limit(exc):
            raise file_size_error(path) from None
        if full:
            raise disk_full_error(path) from None
        raise


# the names atomic_path / atomic_dir give their temporaries: ".<name>.<host>-<pid>.<tempfile's 8 characters>.tmp"
# (or ".old"); nothing else is ever taken for a temporary of the toolkit's
_TMP_RE = re.compile(r"^\..+\.(?P<host>[A-Za-z0-9-]+)-(?P<pid>\d+)\.[a-z0-9_]{8}\.(?:tmp|old)$")
INPUT_FOLDERS = ("raw",)  # input data below a dataset folder: the sweep for stale temporaries never enters them


def artifact_of(path: str | os.PathLike) -> Path:
    """The artifact a temporary of :func:`atomic_path` / :func:`atomic_dir` stands for (other paths unchanged)."""
    p = Path(path)
    if _TMP_RE.match(p.name):
        return p.with_name(p.name[1:].rsplit(".", 3)[0])
    return p


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def is_stale_temporary(p: Path, now: float | None = None) -> bool:
    """A ``.<name>.<host>-<pid>.<random>.tmp`` (or ``.old``), named as the toolkit names its temporaries, whose
    writer is gone: its process on this host no longer runs, or, another host's (a shared cache, where the process
    cannot be asked), it is over a day old. A file not named so is never one, however old."""
    m = _TMP_RE.match(p.name)
    if not m:
        return False
    if m.group("host") == _host():
        pid = int(m.group("pid"))
        return pid != os.getpid() and not _pid_alive(pid)
    try:
        age = (time.time() if now is None else now) - p.lstat().st_mtime
    except FileNotFoundError:
        return False
    return age > STALE_FOREIGN_S


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporaries killed runs left under ``folder``: only files and folders the toolkit named
    (:func:`is_stale_temporary`; never a live run's, never a user's file by its age), and nothing inside the
    dataset's input folders (``raw/``). Returns them, in a fixed (sorted) order."""
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for root, dirs, files in os.walk(folder):
        here = Path(root)
        if here == folder:
            dirs[:] = [d for d in dirs if d not in INPUT_FOLDERS]
        dirs.sort()
        for name in sorted(files) + list(dirs):
            p = here / name
            if not is_stale_temporary(p):
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
            removed.append(p)
        dirs[:] = [d for d in dirs if not _TMP_RE.match(d)]  # a temporary folder's own contents are its own
    return removed


def confined_path(root: str | os.PathLike, relative: object, what: str) -> Path:
    """``root / relative`` for a path named by a string of the user's or of a dataset's tables (a version folder, a
    point cloud's ``filename``): refused in one line naming ``what`` when it is not a relative path that stays
    below ``root`` (absolute, empty, or climbing out with ``..``). Lexical: links inside a dataset copy are its
    owner's layout and are followed as they are."""
    text = relative if isinstance(relative, str) else ""
    rel = PurePosixPath(text)
    if not text or rel.is_absolute() or ".." in rel.parts or "\x00" in text:
        raise DataError(f"{what} {relative!r}: not a relative path below {root}",
                        hint="a path inside the dataset folder, without a leading / or '..'")
    return Path(root) / rel


def cache_relative(path: str | os.PathLike, base: str | os.PathLike) -> str:
    """``path`` as stored in the cache: relative to ``base`` (its dataset folder), so that a copied or moved cache
    stands on its own; a path outside it (an input such as a V2X-Sim copy) is stored absolute."""
    p, b = Path(path).absolute(), Path(base).absolute()
    try:
        return p.relative_to(b).as_posix()
    except ValueError:
        return str(p)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented, strict JSON atomically (NaN and infinities become null)."""
    path = Path(path)
    text = json.dumps(finite_json(obj), indent=2, sort_keys=False, default=_json_default, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def finite_json(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, inf) replaced by None, so that the JSON written is valid."""
    import numpy as np

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_json(obj.tolist())
    return obj


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_json(obj: Any) -> str:
    """Hash of a JSON-able object in canonical form (sorted keys)."""
    return sha256_bytes(json.dumps(obj, sort_keys=True, default=_json_default).encode())


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def provenance(schema_version: int, config: Any, input_hash: str, **extra: Any) -> dict[str, Any]:
    """The provenance record every artifact carries (HDF5 attrs or JSON sidecar)."""
    rec = {
        "schema_version": int(schema_version),
        "config": json.dumps(config, sort_keys=True, default=_json_default),
        "input_hash": input_hash,
        "package_version": __version__,
    }
    rec.update(extra)
    return rec


def record_describes_detector(summary: Any, detector_path: str | os.PathLike) -> bool:
    """Whether ``results/pretrain.json`` (``summary``) was written for the detector now in ``detector_path``: the
    record is written last, so a pretrain stopped after replacing the detector leaves an older record, which
    describes (and reports the AP of) another detector."""
    try:
        return summary["detector"]["sha256"] == sha256_file(detector_path)
    except (KeyError, TypeError, OSError):
        return False


def read_checked_zip(path: str | os.PathLike, what: str, fix: str) -> bytes:
    """The bytes of a file torch will load, once every member's CRC-32 matched where it is a zip archive (every ``.pt``
    torch writes is one): torch's reader checks none, so one flipped bit in a checkpoint's tensors would load as
    other weights, silently. A failure is a one-line :class:`CacheError` naming the file and the member; a file that
    is no zip archive is returned as it is, for the loader's own checks (``weights_only`` refuses pickled code)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CacheError(f"{path}: cannot read the {what} ({exc.strerror or type(exc).__name__})", hint=fix) from None
    if not zipfile.is_zipfile(io.BytesIO(data)):
        return data  # not a zip archive (torch's legacy format, or no torch file at all): the loader's own checks
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            bad = zf.testzip()
    except Exception as exc:  # not a zip, a truncated one, a damaged header or directory
        raise CacheError(f"{path}: corrupt {what} (not a whole zip archive: {type(exc).__name__})", hint=fix) from None
    if bad is not None:
        raise CacheError(f"{path}: corrupt {what}: its member '{bad}' fails its CRC-32 check (changed on disk)",
                         hint=fix)
    return data


ATTRS_DIGEST = "attrs_sha256"  # the HDF5 attribute holding the SHA-256 of a cache file's other attributes


def _plain_attr(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if hasattr(v, "tolist"):  # numpy scalars and arrays, as h5py returns them
        return v.tolist()
    return v


def attrs_digest(attrs: Any) -> str:
    """SHA-256 of an HDF5 file's attributes but :data:`ATTRS_DIGEST` (canonical JSON, keys sorted): HDF5 checksums
    datasets, never attributes, so a changed ``bev_range_m`` or token would read as current."""
    plain = {str(k): _plain_attr(v) for k, v in attrs.items() if k != ATTRS_DIGEST}
    return sha256_bytes(json.dumps(plain, sort_keys=True, allow_nan=True).encode())


def check_attrs_digest(attrs: Any, path: str | os.PathLike, fix: str) -> None:
    """A one-line :class:`CacheError` when the file's attributes no longer match the digest written with them (a
    file written before digests has none and passes)."""
    stored = attrs.get(ATTRS_DIGEST)
    if stored is None:
        return
    if _plain_attr(stored) != attrs_digest(attrs):
        raise CacheError(f"{path}: its attributes were changed after it was written (their SHA-256 no longer "
                         "matches)", hint=fix)


def available_memory_bytes() -> int | None:
    """The memory the kernel says is available now (``MemAvailable`` of /proc/meminfo), else the physical memory;
    None where neither can be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(need_bytes: float, what: str, hint: str) -> None:
    """A one-line error before allocating ``need_bytes`` for ``what`` when the machine does not have them available
    (a documented bound such as ``memory_size`` can still be more than this machine holds)."""
    avail = available_memory_bytes()
    if avail is not None and need_bytes > avail:
        raise SchedcpError(f"{what} needs {need_bytes / 2 ** 30:.1f} GiB, and this machine has "
                           f"{avail / 2 ** 30:.1f} GiB available", hint=hint)
