"""Atomic, non-clobbering writes, and sets of outputs published together.

Every file lfdeconv writes goes to a temporary file in the destination folder first and is moved
into place with :func:`os.replace` only once it is complete, so a crash never leaves a half-written
output under the final name. Existing outputs are refused unless ``overwrite=True``, and an output
may never be one of the run's inputs.

A run that writes several files stages them in a hidden folder beside them (:class:`OutputSet`)
and publishes them together at the end, so that a failure leaves none of them, not a partial set.

Temporary files and staging folders carry the host and process id of their writer
(``.volume.tif.lfdHOST-PID-x8k2.part.tif``). One whose process has ended on this machine (it was
killed, say) is stale and is removed the next time lfdeconv writes into that folder; entries of
other machines sharing the folder are left alone.
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import tempfile
from pathlib import Path
from typing import Iterable, Iterator, Sequence

from lfdeconv.core.resources import format_bytes
from lfdeconv.io.errors import OutputExistsError

PathLike = str | os.PathLike

HOST = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:32] or "host"
#: ``.NAME.lfdHOST-PID-RANDOM.part.EXT`` (a temporary file) or ``.lfdeconv-staging.HOST-PID.RANDOM`` (a staging folder).
_STALE = re.compile(r"^\.(?:.+\.lfd(?P<host>[A-Za-z0-9]*)-(?P<pid>\d+)-[^.]+\.part.*"
                    r"|lfdeconv-staging\.(?P<shost>[A-Za-z0-9]*)-(?P<spid>\d+)\..+)$")


def writer_tag() -> str:
    """``HOST-PID`` of this process, as lfdeconv's temporary files and staging folders carry it."""
    return f"{HOST}-{os.getpid()}"




def process_gone(host: str, pid: int) -> bool:
    """Whether process ``pid`` of ``host`` has certainly ended (False when it cannot be known)."""
    if host != HOST or os.name != "posix":  # another machine sharing the folder, or no kill(pid, 0)
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # exists, owned by someone else
        return False
    return False


def remove_stale_parts(folder: PathLike) -> list[Path]:
    """Remove the temporary files and staging folders in ``folder`` whose writer has ended; return them.

    Only entries named by lfdeconv's writers on this machine are considered, and only when their
    process no longer runs (a writer that was killed, for example a ``transpose --by-depth``
    stopped with ``kill -9``).
    """
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _STALE.match(entry.name)
        if not m:
            continue
        host, pid = (m["host"], m["pid"]) if m["pid"] is not None else (m["shost"], m["spid"])
        if not process_gone(host, int(pid)):
            continue
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            pass
    return removed


def check_output(path: PathLike, overwrite: bool = False, inputs: Iterable[PathLike] = ()) -> Path:
    """Check that ``path`` may be written; return it as a :class:`Path`.

    Raises :class:`OutputExistsError` if it exists and ``overwrite`` is false, and
    :class:`ValueError` if it is one of ``inputs`` (inputs are never modified) or a folder.
    """
    path = Path(path)
    for inp in inputs:
        try:
            same = Path(inp).resolve() == path.resolve()
        except OSError:
            same = False
        if same:
            raise ValueError(f"output {path} is also an input; choose another output path (inputs are never modified)")
    if path.is_dir():
        raise ValueError(f"output {path} is a folder; give a file name")
    if path.exists() and not overwrite:
        raise OutputExistsError(f"output {path} already exists; pass --overwrite (overwrite=True) to replace it")
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: PathLike, overwrite: bool = False, inputs: Iterable[PathLike] = ()) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it onto ``path`` when the block succeeds.

    The temporary file is removed if the block raises. The existence check runs both before the
    block and again just before the move, so an output that appeared meanwhile is not clobbered.
    """
    path = check_output(path, overwrite, inputs)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_parts(folder)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.lfd{writer_tag()}-", suffix=".part" + path.suffix, dir=folder)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())
    try:
        yield tmp_path
        if path.exists() and not overwrite:
            raise OutputExistsError(f"output {path} appeared while it was being written; nothing was replaced")
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(path: PathLike, data: bytes, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path, overwrite) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def write_text(path: PathLike, text: str, overwrite: bool = False) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return write_bytes(path, text.encode("utf-8"), overwrite)


def make_folder(folder: PathLike) -> list[Path]:
    """Create ``folder`` and its missing parents; return the folders created, outermost first.

    Raises :class:`NotADirectoryError` when the folder or one of its parents is a file, and
    :class:`PermissionError` / :class:`OSError` naming the folder when it cannot be created.
    """
    folder = Path(folder)
    missing = []
    node = folder
    while not node.exists() and node != node.parent:
        missing.append(node)
        node = node.parent
    if not node.is_dir():
        what = "is a file" if node == folder else f"cannot be created: {node} is a file"
        raise NotADirectoryError(f"output folder {folder} {what}; choose another folder")
    created = []
    try:
        for d in reversed(missing):
            os.mkdir(d)
            created.append(d)
    except OSError as exc:
        for d in reversed(created):
            with contextlib.suppress(OSError):
                os.rmdir(d)
        cls = PermissionError if isinstance(exc, PermissionError) else OSError
        raise cls(f"output folder {folder} cannot be created in {node} ({exc.strerror or exc}); "
                  "choose a folder you can write to") from exc
    return created


def check_free_space(folder: PathLike, nbytes: int, what: str = "the outputs") -> None:
    """Raise :class:`OSError` when the file system of ``folder`` has less than ``nbytes`` free."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # unknown: the writes themselves will tell
    if free < nbytes:
        raise OSError(f"not enough space in {folder} for {what}: about {format_bytes(nbytes)} needed, only "
                      f"{format_bytes(free)} free; free some space or choose another folder")


class OutputSet:
    """Files written to a hidden staging folder and published together, or not at all.

    ::

        with OutputSet([out / "volume.tif", out / "metrics.json"]) as outputs:
            write_volume(outputs.staged(out / "volume.tif"), vol)
            write_text(outputs.staged(out / "metrics.json"), text)
            outputs.publish()

    Entering checks every output (:func:`check_output`), creates the folder and the staging
    folder in it (so an unwritable folder is found before any work). :meth:`publish` moves every
    staged file onto its final name; if one move fails, the moves already made are undone and
    replaced files are restored. Leaving the block without publishing (an error) removes the
    staged files and any folder that was created for them.

    Parameters
    ----------
    paths : the final paths; all in one folder.
    overwrite : replace existing outputs. inputs : paths that must not be written.
    """

    def __init__(self, paths: Sequence[PathLike], overwrite: bool = False, inputs: Iterable[PathLike] = ()) -> None:
        self.paths = [check_output(p, overwrite, inputs) for p in paths]
        folders = {p.parent for p in self.paths}
        if len(folders) != 1:
            raise ValueError(f"an output set lives in one folder; got {sorted(map(str, folders))}")
        self.folder = folders.pop()
        self.overwrite = overwrite
        self.published = False
        self._staging: Path | None = None
        self._created: list[Path] = []

    def __enter__(self) -> "OutputSet":
        if self.folder.exists() and not self.folder.is_dir():
            raise NotADirectoryError(f"output folder {self.folder} is a file; choose another folder")
        self._created = make_folder(self.folder)
        remove_stale_parts(self.folder)
        try:
            self._staging = Path(tempfile.mkdtemp(prefix=f".lfdeconv-staging.{writer_tag()}.", dir=self.folder))
        except OSError as exc:
            self._remove_created()
            cls = PermissionError if isinstance(exc, PermissionError) else OSError
            raise cls(f"output folder {self.folder} is not writable ({exc.strerror or exc}); choose a folder you "
                      "can write to") from exc
        return self

    def __exit__(self, *exc: object) -> None:
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None
        if not self.published:
            self._remove_created()

    def _remove_created(self) -> None:
        for d in reversed(self._created):
            with contextlib.suppress(OSError):
                os.rmdir(d)  # only if still empty

    def staged(self, path: PathLike) -> Path:
        """Where to write output ``path`` until :meth:`publish`."""
        path = Path(path)
        if self._staging is None:
            raise RuntimeError("OutputSet.staged() needs an open set (use it as a context manager)")
        if path not in self.paths:
            raise ValueError(f"{path} is not one of this set's outputs")
        return self._staging / path.name

    def publish(self) -> list[Path]:
        """Move every staged file onto its final path (all or nothing); returns the paths."""
        if self._staging is None:
            raise RuntimeError("OutputSet.publish() needs an open set (use it as a context manager)")
        items = [(p, self._staging / p.name) for p in self.paths]
        missing = [str(p.name) for p, s in items if not s.is_file()]
        if missing:
            raise RuntimeError(f"outputs {missing} were not written; nothing was published")
        if not self.overwrite:
            for p, _ in items:
                if p.exists():
                    raise OutputExistsError(f"output {p} appeared while the outputs were written; nothing was "
                                            "replaced")
        backup_dir = self._staging / ".replaced"
        moved: list[tuple[Path, Path]] = []
        backups: list[tuple[Path, Path]] = []
        try:
            for p, s in items:
                if p.exists():
                    backup_dir.mkdir(exist_ok=True)
                    os.replace(p, backup_dir / p.name)
                    backups.append((p, backup_dir / p.name))
                os.replace(s, p)
                moved.append((p, s))
        except BaseException:
            for p, s in reversed(moved):
                with contextlib.suppress(OSError):
                    os.replace(p, s)
            for p, b in reversed(backups):
                with contextlib.suppress(OSError):
                    os.replace(b, p)
            raise
        self.published = True
        return [p for p, _ in items]
