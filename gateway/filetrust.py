"""Whether a file the gateway is about to trust can be changed or swapped by someone else (`gateway run`).

The rule (docs/security.md, "The box"): walking the path from / as the kernel does, every component — each
directory, each symlink followed and the file itself — must be owned by a trusted uid (root or the gateway's own
user), and none may be group- or world-writable, except a directory with the sticky bit (like /tmp), in which
only an entry's owner may rename or delete it, and every entry on the path is owned by a trusted uid already.
A symlink's own mode is ignored (Linux always shows 0777 and never uses it). A missing file is no problem here:
the loader names it. The packaged default machine file (no machine_file, no --geometry) is not checked: it is
part of the installed package, trusted as its code is, since whoever can write the one can write the other.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable, Collection

from .errors import InputError

MAX_SYMLINKS = 40
"""Symlinks followed on one path before giving up, as Linux does (ELOOP)."""


class UntrustedFile(InputError):
    """A config, machine or calibration file others than root or the gateway's user could change (exit 2)."""


def trusted_uids() -> frozenset[int]:
    """Root and the process's own effective user: the only owners whose files `gateway run` will read."""
    return frozenset({0, os.geteuid()})


def _writable_by(mode: int) -> str | None:
    """'group-', 'world-' or 'group- and world-' for the write bits others have, None when they have none."""
    group, world = bool(mode & stat.S_IWGRP), bool(mode & stat.S_IWOTH)
    if group and world:
        return "group- and world-"
    return "group-" if group else "world-" if world else None


def entry_problem(st: os.stat_result, trusted: Collection[int]) -> str | None:
    """What lets someone else change or replace one path entry, from its lstat result; None when nothing does."""
    if st.st_uid not in trusted:
        return (f"is owned by uid {st.st_uid}, not by root or the gateway's user "
                f"(uid {', '.join(str(u) for u in sorted(trusted))}): its owner can change it")
    if stat.S_ISLNK(st.st_mode):
        return None
    writable = _writable_by(st.st_mode)
    if writable is None:
        return None
    mode = f"mode {stat.S_IMODE(st.st_mode):04o}"
    if stat.S_ISDIR(st.st_mode):
        if st.st_mode & stat.S_ISVTX:
            return None
        return f"is {writable}writable ({mode}) without the sticky bit: others can swap what is in it"
    return f"is {writable}writable ({mode}): others can change it"


def _label(where: str, st: os.stat_result, links: int) -> str:
    """How an error names one entry on the path: the symlink, a directory, the file (or a symlink's target)."""
    if stat.S_ISLNK(st.st_mode):
        return f"the symlink {where}"
    if stat.S_ISDIR(st.st_mode):
        return f"its directory {where}"
    return f"its target {where}" if links else "the file"


def path_problem(path: str | os.PathLike[str], trusted: Collection[int], *,
                 lstat: Callable[[str], os.stat_result] = os.lstat,
                 readlink: Callable[[str], str] = os.readlink, cwd: Callable[[], str] = os.getcwd) -> str | None:
    """Why a file cannot be trusted ('its directory /x is world-writable ...'), or None; see the module docstring."""
    text = os.fspath(path)
    pending = list(reversed((text if text.startswith("/") else f"{cwd()}/{text}").split("/")))
    current, where, links = "/", "/", 0
    while True:
        try:
            st = lstat(where)
        except OSError as exc:
            if exc.errno in (errno.ENOENT, errno.ENOTDIR):
                return None
            return f"cannot check {where}: {exc.strerror or exc}"
        problem = entry_problem(st, trusted)
        if problem is not None:
            return f"{_label(where, st, links)} {problem}"
        if stat.S_ISLNK(st.st_mode):
            links += 1
            if links > MAX_SYMLINKS:
                return f"more than {MAX_SYMLINKS} symlinks on the way to the file"
            target = readlink(where)
            if target.startswith("/"):
                current = "/"
            pending.extend(reversed(target.split("/")))
        else:
            current = where
        name = ""
        while pending and name in ("", ".", ".."):
            name = pending.pop()
            if name == "..":
                current = os.path.dirname(current)
        if name in ("", ".", ".."):
            return None
        where = os.path.join(current, name)


def require_trusted(path: str | os.PathLike[str] | None, trusted: Collection[int]) -> None:
    """Raise UntrustedFile naming the file and what is wrong when others could change it; None passes (packaged)."""
    if path is None:
        return
    problem = path_problem(path, trusted)
    if problem is not None:
        raise UntrustedFile(os.fspath(path), None, f"refused: {problem}")
