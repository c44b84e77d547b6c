r"""Whether a group is its user's *private* group, so that group-write on a directory of theirs opens it to no one.

Debian and Ubuntu give every user a group of their own (``USERGROUPS_ENAB`` in ``login.defs``)
and, through ``pam_umask``, the umask 002 for such users: every directory they make without an
explicit mode, ``~/.cache`` made by some other program among them, is then 0775. The cache's
ancestor rule (:func:`cbfverify._cache.check_ancestors`, OpenSSH's ``StrictModes``) refuses a
group-writable ancestor, and such a user would compile every kernel again in every process. Yet
group-write in a group whose only member is the owner gives write access to no one else.

:func:`private_group_problem` accepts that case with the rule Debian patches into OpenSSH's
``StrictModes`` (``debian/patches/user-group-modes.patch``, "Allow harmless group-writability",
``secure_permissions`` in ``misc.c``: a group-writable path is accepted when its group's only
member is the path's owner), made stricter, and it **fails closed**: each condition must be shown,
and the reason returned names the first one that is not.

1. The user is not root (root's paths keep the plain rule).
2. The directory's group is the user's primary group, and the group's name is the user's name
   (the user-private-group convention).
3. The group lists no supplementary member but, at most, the user.
4. No other account has that group as its primary group: every account is enumerated
   (``pwd.getpwall``), which sees every account only when the account and group databases come
   from local, enumerable sources. So ``/etc/nsswitch.conf`` must exist and its ``passwd:`` and
   ``group:`` lines (exactly one each) name only ``files``, ``systemd`` (glibc's nss-systemd:
   systemd's dynamic and homed users, whose ids lie above 60000; the group id must then be in
   1-60000) or ``compat`` with no NIS ``+``/``-`` entry in ``/etc/passwd`` and ``/etc/group``,
   and no ``[...]`` action; and nscd's socket must not exist (glibc would answer lookups from
   nscd's cache, filled under its own configuration). LDAP, SSSD, NIS or winbind users are
   thereby never proven absent, and the exception does not apply.

Debian also trusts any NSS source; this does not. World-writable directories are always refused
(:func:`cbfverify._cache.check_ancestors`), and so is group-write in any shared group.

The system's databases are read through a :class:`GroupDatabase`, so that the rule can be tested
on made-up accounts (the tests run as root, where it never applies).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

__all__ = ["LOCAL_SOURCES", "NSCD_SOCKETS", "SYSTEMD_REGULAR_MAX", "Account", "Group", "GroupDatabase",
           "private_group_problem", "system_database"]

#: NSS sources whose accounts ``getpwent`` enumerates in full (``compat`` only without NIS entries).
LOCAL_SOURCES: frozenset[str] = frozenset({"files", "systemd", "compat"})

#: The highest id of systemd's range of regular users (systemd's ``docs/UIDS-GIDS.md``: its dynamic
#: users, 61184-65519, and homed users, 60001-60513, lie above it).
SYSTEMD_REGULAR_MAX: int = 60000

#: Where nscd listens (glibc's ``_PATH_NSCDSOCKET``, and its older location).
NSCD_SOCKETS: tuple[str, ...] = ("/var/run/nscd/socket", "/run/nscd/socket")


class Account(NamedTuple):
    """One account: name, uid and primary gid (the fields of ``pwd.struct_passwd`` the rule reads)."""

    name: str
    uid: int
    gid: int


class Group(NamedTuple):
    """One group: name, gid and its listed (supplementary) members."""

    name: str
    gid: int
    members: tuple[str, ...]


@dataclass(frozen=True)
class GroupDatabase:
    """The lookups the rule needs: accounts, groups, ``/etc`` files and whether nscd runs.

    Each is a function; :func:`system_database` gives the system's. A lookup that fails returns
    ``None`` (no such account, group or file).
    """

    account: Callable[[int], Account | None]
    group: Callable[[int], Group | None]
    accounts: Callable[[], Sequence[Account]]
    etc_file: Callable[[str], str | None]
    nscd_running: Callable[[], bool] = field(default=lambda: False)


def _account(uid: int) -> Account | None:
    import pwd

    try:
        pw = pwd.getpwuid(uid)
    except KeyError:
        return None
    return Account(pw.pw_name, pw.pw_uid, pw.pw_gid)


def _group(gid: int) -> Group | None:
    import grp

    try:
        gr = grp.getgrgid(gid)
    except KeyError:
        return None
    return Group(gr.gr_name, gr.gr_gid, tuple(gr.gr_mem))


def _accounts() -> list[Account]:
    import pwd

    return [Account(pw.pw_name, pw.pw_uid, pw.pw_gid) for pw in pwd.getpwall()]


def _etc_file(name: str) -> str | None:
    try:
        return (Path("/etc") / name).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None


def _nscd_running() -> bool:
    return any(os.path.exists(s) for s in NSCD_SOCKETS)


def system_database() -> GroupDatabase:
    """The system's accounts and groups (``pwd``, ``grp``), ``/etc`` and nscd's socket."""
    return GroupDatabase(_account, _group, _accounts, _etc_file, _nscd_running)


def _lines(nsswitch: str, db: str) -> list[str]:
    """What follows ``db:`` on each of ``nsswitch.conf``'s lines for ``db`` (comments removed)."""
    out = []
    for raw in nsswitch.splitlines():
        name, colon, rest = raw.split("#", 1)[0].strip().partition(":")
        if colon and name.strip() == db:
            out.append(rest)
    return out


def _sources(nsswitch: str, db: str) -> list[str] | str:
    """The sources of ``db``'s one line of ``nsswitch.conf``, or why they cannot be trusted."""
    lines = _lines(nsswitch, db)
    if len(lines) != 1:
        return f"/etc/nsswitch.conf has {len(lines)} '{db}:' lines, not one"
    if "[" in lines[0]:
        return f"/etc/nsswitch.conf's '{db}:' line has an action item"
    sources = lines[0].split()
    if not sources:
        return f"/etc/nsswitch.conf's '{db}:' line names no source"
    return sources


def _local_problem(database: GroupDatabase) -> tuple[str | None, bool]:
    """(Why the account and group databases may not be enumerated in full, or None; whether systemd is a source)."""
    text = database.etc_file("nsswitch.conf")
    if text is None:
        return "/etc/nsswitch.conf cannot be read", False
    systemd = False
    for db in ("passwd", "group"):
        sources = _sources(text, db)
        if isinstance(sources, str):
            return sources, False
        for s in sources:
            if s not in LOCAL_SOURCES:
                return (f"/etc/nsswitch.conf's '{db}:' line names the source {s!r}, which may hold accounts "
                        "not listed"), False
            if s == "compat":
                if _lines(text, f"{db}_compat"):
                    return f"/etc/nsswitch.conf has a '{db}_compat:' line", False
                body = database.etc_file(db)
                if body is None:
                    return f"/etc/{db} cannot be read", False
                if any(ln.lstrip().startswith(("+", "-")) for ln in body.splitlines()):
                    return f"/etc/{db} has NIS +/- entries", False
            systemd |= s == "systemd"
    if database.nscd_running():
        return "nscd runs (its cache answers the lookups)", False
    return None, systemd


def private_group_problem(uid: int, gid: int, database: GroupDatabase | None = None) -> str | None:
    """Why group ``gid`` may hold someone besides user ``uid``, or ``None`` when it is provably theirs alone.

    Parameters
    ----------
    uid
        The owner of the group-writable directory (the current user).
    gid
        The directory's group.
    database
        The accounts and groups (:func:`system_database` when None).

    Returns
    -------
    str or None
        ``None`` only when every condition of the module docstring holds.
    """
    if uid == 0:
        return "root's directories never get the private-group exception"
    db = system_database() if database is None else database
    problem, systemd = _local_problem(db)
    if problem is not None:
        return problem
    me = db.account(uid)
    if me is None:
        return f"uid {uid} has no account"
    if me.gid != gid:
        return f"group {gid} is not the primary group ({me.gid}) of {me.name}"
    gr = db.group(gid)
    if gr is None:
        return f"group {gid} does not exist"
    if gr.name != me.name:
        return f"group {gid} is named {gr.name!r}, not {me.name!r} (not a user-private group)"
    others = [m for m in gr.members if m != me.name]
    if others:
        return f"group {gr.name!r} lists other members ({', '.join(sorted(others))})"
    if systemd and not 1 <= gid <= SYSTEMD_REGULAR_MAX:
        return f"group {gid} is outside 1-{SYSTEMD_REGULAR_MAX}, where nss-systemd may hold accounts not listed"
    sharing = sorted(a.name for a in db.accounts() if a.gid == gid and a.uid != uid)
    if sharing:
        return f"group {gr.name!r} is also the primary group of {', '.join(sharing)}"
    return None
