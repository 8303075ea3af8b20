"""Every output of this project is created here, never through a symbolic link.

A file is created new (``O_CREAT | O_EXCL | O_NOFOLLOW``): a symlink at its name, dangling or
not, is refused, never followed; ``--force`` removes what is there first (a symlink itself, not
its target) and then creates a new file, so it replaces and never writes through. A run folder
is created and then entered by file descriptor (``O_DIRECTORY | O_NOFOLLOW``, and it must be
this user's): everything in it is created relative to that descriptor, so swapping the folder
for a symlink (a user who owns ``runs/`` could) redirects nothing. Libraries that open files by
name (Rerun, Zenoh's credentials) are given ``/proc/self/fd/N``: the very file (or folder)
created here, whatever its name points to by then.
"""

import datetime
import errno
import os
import stat
from pathlib import Path
from typing import BinaryIO

from thmas_hil.errors import ThmasError

#: a new file, never through a symlink
_NEW = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC


def _why(e: OSError, name: str | Path, dir_fd: int | None = None) -> str:
    """What went wrong making ``name``, as a user reads it."""
    try:
        link = stat.S_ISLNK(os.lstat(name, dir_fd=dir_fd).st_mode)
    except OSError:
        link = False
    if link or e.errno == errno.ELOOP:
        return "it is a symbolic link (outputs are never written through one)"
    if e.errno == errno.EEXIST:
        return "it exists (add --force to replace it)"
    return e.strerror or str(e)


def _clear(name: str, dir_fd: int | None, what: str, shown: str) -> None:
    """Remove ``name`` (a file or a symlink, never a folder) for --force."""
    try:
        st = os.lstat(name, dir_fd=dir_fd)
    except FileNotFoundError:
        return
    if stat.S_ISDIR(st.st_mode):
        raise ThmasError(f"{what} {shown}: it is a folder; give a file name")
    os.unlink(name, dir_fd=dir_fd)


class Output:
    """A new file, open for writing; ``path`` for messages, :attr:`fd_path` for a library
    that must open it by name."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self.file: BinaryIO = os.fdopen(fd, "wb")

    @property
    def fd_path(self) -> str:
        return f"/proc/self/fd/{self.file.fileno()}"

    def close(self) -> None:
        self.file.close()

    def discard(self) -> None:
        """Close and remove it (an output whose run failed before it was written)."""
        self.file.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> "Output":
        return self

    def __exit__(self, kind: type[BaseException] | None, *exc: object) -> None:
        """Closed; removed when the block failed (nothing half-written is left)."""
        if kind is None:
            self.close()
        else:
            self.discard()


def new_file(path: str | Path, force: bool, what: str = "output", mode: int = 0o644) -> Output:
    """Create ``path`` as a new file now (``force``: replacing what is there); its folder is
    created when missing. Raises :class:`ThmasError` in one line."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        if force:
            _clear(str(p), None, what, str(p))
        return Output(p, os.open(p, _NEW, mode))
    except ThmasError:
        raise
    except OSError as e:
        raise ThmasError(f"{what} {p}: {_why(e, p)}") from None


class Folder:
    """A folder of this user's, held open by descriptor; files are made inside it."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self.fd = fd

    @classmethod
    def create(cls, path: str | Path, force: bool = False, what: str = "run folder") -> "Folder":
        """Make ``path`` (0700) and enter it; an existing one only with ``force`` (and only a
        real folder of this user's, never a symlink)."""
        p = Path(path)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.mkdir(p, 0o700)
            except FileExistsError:
                if not force:
                    raise
            fd = os.open(p, _DIR)
        except OSError as e:
            raise ThmasError(f"{what} {p}: {_why(e, p)}") from None
        st = os.fstat(fd)
        if st.st_uid != os.geteuid():
            os.close(fd)
            raise ThmasError(f"{what} {p}: it belongs to another user (uid {st.st_uid})")
        os.fchmod(fd, 0o700)
        return cls(p, fd)

    @classmethod
    def for_run(cls, name: str, out: str | None = None, force: bool = False) -> "Folder":
        """A run's folder: ``out`` (refused when it exists, unless ``force``, which replaces
        the files it writes) or a new ``runs/<name>-<time>[-n]`` that no other run shares."""
        if out is not None:
            return cls.create(out, force)
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        for n in range(1, 1000):
            folder = Path("runs") / (f"{name}-{stamp}" + (f"-{n}" if n > 1 else ""))
            if os.path.lexists(folder):
                continue
            try:
                return cls.create(folder)
            except ThmasError:
                if not os.path.lexists(folder):  # not taken meanwhile by another run: an error
                    raise
        raise ThmasError(f"runs/{name}-{stamp}: no free run folder name")

    def fd_path(self, name: str) -> str:
        """``name`` in this folder, as a path that reaches it through the descriptor."""
        return f"/proc/self/fd/{self.fd}/{name}"

    def _new(self, name: str, mode: int) -> int:
        try:
            _clear(name, self.fd, "file", str(self.path / name))
            return os.open(name, _NEW, mode, dir_fd=self.fd)
        except OSError as e:
            raise ThmasError(f"{self.path / name}: {_why(e, name, self.fd)}") from None

    def open(self, name: str, mode: int = 0o600) -> BinaryIO:
        """A new file ``name`` in this folder, replacing one of that name."""
        return os.fdopen(self._new(name, mode), "wb")

    def output(self, name: str, mode: int = 0o644) -> Output:
        """A new file ``name`` in this folder, as an :class:`Output`."""
        return Output(self.path / name, self._new(name, mode))

    def write(self, name: str, text: str, mode: int = 0o600) -> Path:
        """Write ``text`` to a new file ``name`` (its mode set from its first byte)."""
        with self.open(name, mode) as f:
            f.write(text.encode())
        return self.path / name

    def close(self) -> None:
        os.close(self.fd)

    def __enter__(self) -> "Folder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
