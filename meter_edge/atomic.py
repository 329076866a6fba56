"""Never a half-written file: write to a temporary file beside the target, then rename.

The one implementation every writer in meter-edge uses (exports, sidecars, engines, depth maps,
reports, checkpoints). Torch-free and dependency-free, Python 3.8.
"""
import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import Iterator, Optional, Sequence, Union

from .errors import OutputError

PathLike = Union[str, Path]

# mkstemp makes 0600 files; outputs get the permissions a plain open() would give them.
_UMASK = os.umask(0)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK


def check_output_file(path: PathLike, overwrite: bool = False, option: str = "--output",
                      example: str = "out.json", suffixes: Sequence[str] = ()) -> Path:
    """Refuse, before any work, an output path that cannot become a new file: a folder, an
    existing file (unless ``overwrite``), a missing or unwritable parent folder, and, where
    ``suffixes`` are given, a name with another extension (what is written is that format,
    whatever the name). ``option`` names the flag in the messages; ``example`` is a file name to
    suggest."""
    p = Path(path).expanduser()
    try:  # a stat can fail beyond "missing": a name too long for the filesystem, a loop of links...
        if p.is_dir():
            raise OutputError("%s is a folder: give a file path such as %s" % (p, p / example))
        if suffixes and p.suffix.lower() not in suffixes:
            raise OutputError("%s %s must end in %s: e.g. %s %s" % (option, p, " or ".join(suffixes), option,
                                                                   p.with_name(p.stem + suffixes[0]).name))
        if p.exists() and not overwrite:
            raise OutputError("%s exists: pass --overwrite to replace it, or choose another %s" % (p, option))
        parent = p.parent
        if parent.exists() and not parent.is_dir():
            raise OutputError("%s is a file, not a folder: choose another %s" % (parent, option))
        if not parent.is_dir():
            raise OutputError("folder %s does not exist: create it or choose another %s" % (parent, option))
    except OSError as exc:
        raise OutputError("cannot write %s (%s): choose another %s" % (p, exc.strerror or exc, option)) from None
    why = probe_writable(parent)
    if why is not None:
        raise OutputError("folder %s is not writable (%s): choose another %s" % (parent, why, option))
    return p


def probe_writable(folder: PathLike) -> Optional[str]:
    """Why a new file cannot be made in ``folder``, or None. A real temporary file, made and
    removed: os.access says yes to root on sysfs and read-only mounts."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".meter-edge.", suffix=".probe", dir=str(folder))
    except OSError as exc:
        if exc.errno == errno.ENOENT and os.path.isdir(str(folder)):  # /proc, sysfs: no new files there
            return "it takes no new files"
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(probe)
    return None


DEFAULT_NAME_MAX = 255  # bytes; most Linux filesystems


def name_max(folder: PathLike) -> int:
    """The longest file name (in bytes) the filesystem of ``folder`` (or of its nearest existing
    parent) takes: os.pathconf's PC_NAME_MAX, else :data:`DEFAULT_NAME_MAX`."""
    d = Path(folder)
    while not d.exists() and d != d.parent:
        d = d.parent
    try:
        return int(os.pathconf(str(d), "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return DEFAULT_NAME_MAX


# mkstemp puts 8 random characters between prefix and suffix; a temporary name is at most this
# many bytes longer than the final one (or TEMP_NAME_MIN long), and never over the folder's limit.
TEMP_NAME_EXTRA = 3
TEMP_NAME_MIN = 32


def temp_path_for(path: PathLike) -> Path:
    """A new empty temporary file next to ``path`` that keeps its extension
    (``.name.XXXXXXXX.part.png``: encoders such as cv2.imwrite and np.savez choose the format
    from it). The name's stem is shortened so that the temporary name is at most
    :data:`TEMP_NAME_EXTRA` bytes longer than ``path``'s name (a name that fits the folder, its
    temporary one fits too). Raises OutputError when the folder cannot be written."""
    p = Path(path)
    suffix = ".part%s" % p.suffix
    limit = min(max(len(os.fsencode(p.name)) + TEMP_NAME_EXTRA, TEMP_NAME_MIN), name_max(p.parent))
    stem = p.stem
    while stem and len(os.fsencode(".%s.%s%s" % (stem, "X" * 8, suffix))) > limit:
        stem = stem[:-1]
    try:
        fd, tmp = tempfile.mkstemp(prefix=".%s." % stem, suffix=suffix, dir=str(p.parent))
    except OSError as exc:
        raise output_error(p, exc) from None
    os.close(fd)
    os.chmod(tmp, FILE_MODE)
    return Path(tmp)


# A full disk, a quota, a file-size limit: all "is the disk full?".
DISK_FULL_ERRNOS = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG)


def output_error(path: PathLike, exc: OSError) -> OutputError:
    """The one line for an OSError while writing ``path``: the file, the OS's reason, what to do.
    An OSError without errno is a short write (numpy's tofile says "N requested and M written"
    and sets none): a full disk, as ENOSPC."""
    code = exc.errno
    if code is None or code in DISK_FULL_ERRNOS:  # no errno: a short write (numpy's "N requested and M written")
        advice = "is the disk full? free space or choose another output folder"
    elif code in (errno.EISDIR, errno.ENOTEMPTY):
        advice = "a folder has that name: move it away or choose another output folder"
    elif code == errno.ENAMETOOLONG:
        advice = "the name is too long for the filesystem: rename the input or choose a shorter output path"
    elif code in (errno.EACCES, errno.EPERM, errno.EROFS):
        advice = "choose a writable output folder"
    else:
        advice = "check the output folder, or choose another"
    return OutputError("cannot write %s (%s): %s" % (path, exc.strerror or exc, advice))


def current_dir() -> Path:
    """The current folder; OutputError when it was deleted under the running shell."""
    try:
        return Path.cwd()
    except FileNotFoundError:
        raise OutputError("the current folder no longer exists (deleted while this shell was in it): cd to a "
                          "folder, or pass --output-dir") from None


def make_cache_dir(folder: PathLike) -> Path:
    """Create a folder of meter-edge's cache ($METER_EDGE_HOME/...) if missing; OutputError in one
    line when it cannot be (read-only, a file of that name, no permission)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError("cannot create the cache folder %s (%s): set METER_EDGE_HOME to a writable folder"
                          % (folder, exc.strerror or exc)) from None
    return folder


@contextlib.contextmanager
def os_errors_named(path: PathLike) -> Iterator[None]:
    """Turn an OSError in the block (ENOSPC, EISDIR, ENAMETOOLONG...) into :func:`output_error`."""
    try:
        yield
    except OSError as exc:
        raise output_error(path, exc) from None


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``, else delete it.
    An OSError in the block or at the rename (a full disk, a folder with that name) is, once the
    temporary file is gone, the one-line OutputError of :func:`output_error` naming ``path``."""
    tmp = temp_path_for(path)
    try:
        yield tmp
        os.replace(str(tmp), str(path))
    except BaseException as exc:
        if tmp.exists():
            tmp.unlink()
        if isinstance(exc, OSError):
            raise output_error(path, exc) from None
        raise


def write_bytes_atomic(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename; OutputError naming
    ``path`` and the OS's reason when it cannot be written (a full disk...)."""
    with atomic_path(path) as tmp, os_errors_named(path):
        with open(str(tmp), "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def write_text_atomic(path: PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))
