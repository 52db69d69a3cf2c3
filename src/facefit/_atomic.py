"""Write files and folders so that a failure never leaves partial output behind, and so
that facefit never removes a file it did not write.

Rules, for every output path facefit writes (``-o``):

- Output is assembled in a temporary folder beside the target, named
  ``.<name>.facefit-tmp-<random>`` and holding an owner file (:data:`OWNER_FILE`: host and
  process id); it is renamed onto the target at the end, and removed on any error,
  ``KeyboardInterrupt`` or ``SIGTERM``. A temporary folder left by a killed run
  (``SIGKILL``, power loss) is removed by the next run writing the same target once its
  owner file proves it is facefit's and its process is gone.
- An output folder holds :data:`MANIFEST` (``.facefit-manifest.json``), the list of the
  files facefit wrote into it. Re-using the folder replaces those files and removes the
  ones the new run does not write; anything else in it (the user's own files) is kept.
- :func:`check_output_folder`, called before any work, refuses the current folder (or one
  of its parents), ``/`` and ``$HOME``, a non-empty folder without a manifest (one facefit
  did not create) unless ``overwrite=True`` (facefit then still replaces only the files it
  writes), and a target it cannot write to.
- :func:`check_output_file` refuses an existing file that facefit did not write, unless
  ``overwrite=True``, and never replaces a folder with a file.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from facefit.errors import FacefitError

#: The list of files facefit wrote into an output folder.
MANIFEST = ".facefit-manifest.json"
#: Proof of ownership inside a temporary folder.
OWNER_FILE = ".facefit-tmp-owner.json"
TEMP_TAG = "facefit-tmp-"

#: Resolved output paths this process was allowed (``overwrite=True``) to write into
#: although facefit did not create them.
_APPROVED: set[Path] = set()


class OutputError(FacefitError):
    """An output path that facefit refuses to write (it would lose the user's files)."""


# ------------------------------------------------------------------ manifests
def read_manifest(folder: str | os.PathLike) -> dict | None:
    """The manifest of a facefit output folder, or ``None`` when it has none (or a damaged
    one, which proves nothing)."""
    try:
        data = json.loads((Path(folder) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("facefit_output") != 1:
        return None
    files = data.get("files")
    dirs = data.get("dirs", [])
    if not (isinstance(files, list) and all(_safe_relative(f) for f in files)
            and isinstance(dirs, list) and all(_safe_relative(d) for d in dirs)):
        return None
    return {"files": list(files), "dirs": list(dirs)}


def _safe_relative(name) -> bool:
    """A manifest entry may only name a path inside its folder."""
    if not isinstance(name, str) or not name or "\\" in name or "\0" in name:
        return False
    parts = Path(name).parts
    return not Path(name).is_absolute() and ".." not in parts and name == Path(name).as_posix()


def _write_manifest(folder: Path, files: list[str], dirs: list[str]) -> None:
    tmp = folder / f"{MANIFEST}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"facefit_output": 1, "files": sorted(files),
                               "dirs": sorted(dirs)}, indent=1), encoding="utf-8")
    os.replace(tmp, folder / MANIFEST)


def _tree(folder: Path) -> tuple[list[str], list[str]]:
    """Relative posix paths of the files and sub-folders under ``folder``."""
    files, dirs = [], []
    for root, subdirs, names in os.walk(folder):
        rel = Path(root).relative_to(folder)
        dirs.extend((rel / d).as_posix() for d in subdirs)
        files.extend((rel / n).as_posix() for n in names if n != MANIFEST or rel.parts)
    return files, dirs


# ------------------------------------------------------------------ checks
def _forbidden(resolved: Path) -> str | None:
    if resolved == Path(resolved.anchor):
        return "the root folder"
    home = os.environ.get("HOME")
    if home and resolved == Path(home).resolve():
        return "your home folder ($HOME)"
    cwd = Path.cwd().resolve()
    if resolved == cwd:
        return "the current folder"
    if resolved in cwd.parents:
        return "a parent of the current folder"
    return None


def _existing_ancestor(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path(path.anchor)


def _check_writable(path: Path) -> None:
    """Prove that a temporary folder can be made beside ``path`` (and, when ``path`` is an
    existing folder, inside it), by making and removing one."""
    parent = _existing_ancestor(path.parent)
    if not parent.is_dir():
        raise OutputError(f"{path}: cannot be created, {parent} is not a folder")
    targets = [parent] + ([path] if path.is_dir() else [])
    for folder in targets:
        try:
            probe = tempfile.mkdtemp(prefix=f".{TEMP_TAG}probe-", dir=folder)
            os.rmdir(probe)
        except OSError as exc:
            raise OutputError(f"{path}: cannot write there ({folder}: "
                              f"{exc.strerror or exc})") from None


def check_output_folder(path: str | os.PathLike, *, marker: str | None = None,
                        overwrite: bool = False) -> Path:
    """Check, before any work, that facefit may write the output folder ``path``.

    Parameters
    ----------
    path
        The folder (``-o``).
    marker : str, optional
        A file every facefit output folder of this kind has (``report.json``). A folder
        whose manifest lacks it holds another kind of facefit output and is refused.
    overwrite : bool
        Also write into a non-empty folder that facefit did not create; even then only the
        files facefit writes are replaced, nothing is removed.

    Returns
    -------
    Path

    Raises
    ------
    OutputError
        For ``/``, ``$HOME``, the current folder or a parent of it; a path that is a file
        or a symbolic link; a non-empty folder that facefit did not create (or that holds
        another kind of output), unless ``overwrite``; a location facefit cannot write.
    """
    path = Path(path)
    resolved = path.resolve()
    where = _forbidden(resolved)
    if where is not None:
        raise OutputError(f"{path}: refusing to write output into {where}; choose a new "
                          "folder for -o")
    if path.is_symlink():
        raise OutputError(f"{path}: is a symbolic link; choose a folder for -o")
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder")
    if path.is_dir() and any(p.name != MANIFEST for p in path.iterdir()) \
            and resolved not in _APPROVED and not overwrite:
        manifest = read_manifest(path)
        if manifest is None:
            older = marker is not None and (path / marker).exists()
            reason = ("was written by an older facefit without a manifest of its files"
                      if older else "is not empty and was not created by facefit")
            raise OutputError(f"{path}: folder {reason}; choose another -o folder, or pass "
                              "--overwrite to write into it (facefit then replaces only the "
                              "files it writes and removes nothing else)")
        if marker is not None and marker not in manifest["files"]:
            raise OutputError(f"{path}: folder holds another kind of facefit output (no "
                              f"{marker}); choose another -o folder or pass --overwrite")
    remove_stale_temporaries(path)
    _check_writable(path)
    if overwrite:
        _APPROVED.add(resolved)
    return path


def check_output_file(path: str | os.PathLike, *, overwrite: bool = False,
                      ours: Callable[[Path], bool] | None = None) -> Path:
    """Check, before any work, that facefit may write the output file ``path``.

    An existing file is replaced only when ``overwrite`` or when ``ours(path)`` says that
    facefit wrote it; a folder is never replaced by a file.

    Raises
    ------
    OutputError
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; facefit does not replace a folder with a file")
    if path.exists() and not overwrite and not (ours is not None and ours(path)):
        raise OutputError(f"{path}: exists and was not written by facefit; choose another "
                          "name or pass --overwrite to replace it")
    remove_stale_temporaries(path)
    _check_writable(path)
    if overwrite:
        _APPROVED.add(path.resolve())
    return path


# ------------------------------------------------------------------ temporaries
def _owner() -> dict:
    return {"facefit_tmp": 1, "host": socket.gethostname(), "pid": os.getpid()}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove temporary folders of killed facefit runs that wrote ``path``.

    A folder ``.<name>.facefit-tmp-*`` beside ``path`` is removed only when its owner file
    names this host and a process that no longer runs, and it holds nothing but the owner
    file and the ``<name>`` being assembled.

    Returns
    -------
    list of Path
        The folders removed.
    """
    path = Path(path)
    removed = []
    try:
        candidates = list(path.parent.glob(f".{glob_escape(path.name)}.{TEMP_TAG}*"))
    except OSError:
        return removed
    for folder in candidates:
        try:
            if folder.is_symlink() or not folder.is_dir():
                continue
            owner = json.loads((folder / OWNER_FILE).read_text(encoding="utf-8"))
            if not (isinstance(owner, dict) and owner.get("facefit_tmp") == 1
                    and owner.get("host") == socket.gethostname()
                    and isinstance(owner.get("pid"), int) and not _pid_alive(owner["pid"])):
                continue
            if not {p.name for p in folder.iterdir()} <= {OWNER_FILE, path.name}:
                continue
            shutil.rmtree(folder)
            removed.append(folder)
        except (OSError, ValueError):
            continue
    return removed


def glob_escape(name: str) -> str:
    """``name`` with glob metacharacters made literal."""
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


@contextlib.contextmanager
def _terminate_as_exception() -> Iterator[None]:
    """Turn SIGTERM into ``SystemExit(143)`` while the block runs, so that ``finally``
    clauses remove temporary output (only possible in the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError):  # not the main interpreter
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs and deliver them after it (to the
    handlers in place before), so that creating or removing a temporary folder is never
    cut in half: a Ctrl-C that landed there left ``.<name>.facefit-tmp-*`` behind. Only
    the main thread can do this; elsewhere the block just runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {}
    try:
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda n, frame: pending.append(n))
    except (ValueError, OSError):  # not the main interpreter
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        yield
        return
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(pending):
            signal.raise_signal(signum)


# ------------------------------------------------------------------ writing
@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it onto ``path`` only on success.

    Works for files and for folders (the caller creates whichever it needs at the
    yielded path). The temporary name keeps the final suffix so that writers that
    dispatch on the extension (numpy, trimesh) still see the right one.

    A file replaces an existing file (never a folder). A folder becomes ``path`` with a
    :data:`MANIFEST` of its files; when ``path`` is an existing folder, the files of the new
    one are moved into it, files listed in its old manifest that the new run did not write
    are removed, and everything else in it is kept (see the module docstring).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _terminate_as_exception():
        tmp_dir = None
        try:
            with _signals_deferred():  # the folder exists exactly when tmp_dir names it
                tmp_dir = Path(tempfile.mkdtemp(prefix=f".{path.name}.{TEMP_TAG}",
                                                dir=path.parent))
                (tmp_dir / OWNER_FILE).write_text(json.dumps(_owner()), encoding="utf-8")
            tmp = tmp_dir / path.name
            yield tmp
            if tmp.is_dir():
                _commit_folder(tmp, path)
            elif tmp.exists():
                if path.is_dir() and not path.is_symlink():
                    raise OutputError(f"{path}: is a folder; facefit does not replace a "
                                      "folder with a file")
                os.replace(tmp, path)
            else:
                raise FileNotFoundError(f"nothing was written to {tmp}")
        finally:
            if tmp_dir is not None:
                with _signals_deferred():
                    shutil.rmtree(tmp_dir, ignore_errors=True)


def _commit_folder(tmp: Path, path: Path) -> None:
    files, dirs = _tree(tmp)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise OutputError(f"{path}: exists and is not a folder")
    if not path.exists() or not any(path.iterdir()):
        _write_manifest(tmp, files, dirs)
        if path.exists():
            path.rmdir()  # empty: nothing of the user's is lost
        os.replace(tmp, path)
        return
    old = read_manifest(path)
    if old is None and path.resolve() not in _APPROVED:
        raise OutputError(f"{path}: folder is not empty and was not created by facefit; "
                          "pass --overwrite to write into it")
    old = old or {"files": [], "dirs": []}
    for rel in files:
        target = path / rel
        if target.is_dir() and not target.is_symlink():
            raise OutputError(f"{target}: is a folder where facefit writes a file")
    for rel in dirs:
        target = path / rel
        if target.is_symlink() or (target.exists() and not target.is_dir()):
            raise OutputError(f"{target}: is a file or link where facefit writes a folder")
    # A union manifest first: should the moves below be interrupted, the next run still
    # knows every file facefit wrote here.
    _write_manifest(path, sorted(set(files) | set(old["files"])),
                    sorted(set(dirs) | set(old["dirs"])))
    for rel in sorted(dirs, key=len):
        (path / rel).mkdir(exist_ok=True)
    for rel in files:
        os.replace(tmp / rel, path / rel)
    for rel in set(old["files"]) - set(files):
        target = path / rel
        if target.is_file() or target.is_symlink():
            target.unlink()
    for rel in sorted(set(old["dirs"]) - set(dirs), key=len, reverse=True):
        with contextlib.suppress(OSError):  # only when empty: the user's files stay
            (path / rel).rmdir()
    _write_manifest(path, files, dirs)
