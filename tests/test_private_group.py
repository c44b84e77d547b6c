"""The user-private-group exception of the cache's ancestor rule (cbfverify._private_group).

Made-up accounts and /etc files (the tests run as root, where the exception never applies):
every condition of the rule, shown to refuse when it fails, and the cache's ancestor check
accepting a group-writable ancestor only in a private group.
"""

from __future__ import annotations

import os
import stat
from dataclasses import replace
from pathlib import Path

import pytest

from cbfverify import _cache
from cbfverify._private_group import (
    SYSTEMD_REGULAR_MAX,
    Account,
    Group,
    GroupDatabase,
    private_group_problem,
    system_database,
)

ALICE = 12345
NSSWITCH = "passwd:   files systemd   # local\ngroup:    files systemd\nhosts: files dns\n"


def _db(*, accounts: tuple[Account, ...] = (Account("root", 0, 0), Account("alice", ALICE, ALICE)),
        groups: tuple[Group, ...] = (Group("root", 0, ()), Group("alice", ALICE, ())),
        etc: dict[str, str] | None = None, nscd: bool = False) -> GroupDatabase:
    files = {"nsswitch.conf": NSSWITCH} if etc is None else etc
    return GroupDatabase(
        account=lambda uid: next((a for a in accounts if a.uid == uid), None),
        group=lambda gid: next((g for g in groups if g.gid == gid), None),
        accounts=lambda: accounts,
        etc_file=files.get,
        nscd_running=lambda: nscd,
    )


def test_a_user_private_group_is_accepted() -> None:
    assert private_group_problem(ALICE, ALICE, _db()) is None
    # Debian's convention also lists the owner as the group's one member: still no one else.
    assert private_group_problem(ALICE, ALICE, _db(groups=(Group("alice", ALICE, ("alice",)),))) is None


@pytest.mark.parametrize(("db", "uid", "gid", "reason"), [
    (_db(), 0, 0, "root's directories"),
    (_db(), ALICE, 100, "not the primary group"),
    (_db(groups=(Group("staff", ALICE, ()),)), ALICE, ALICE, "not a user-private group"),
    (_db(groups=(Group("alice", ALICE, ("alice", "bob")),)), ALICE, ALICE, "lists other members (bob)"),
    (_db(accounts=(Account("alice", ALICE, ALICE), Account("bob", 12346, ALICE))), ALICE, ALICE,
     "also the primary group of bob"),
    (_db(accounts=()), ALICE, ALICE, "has no account"),
    (_db(groups=()), ALICE, ALICE, "does not exist"),
    (_db(etc={}), ALICE, ALICE, "nsswitch.conf cannot be read"),
    (_db(etc={"nsswitch.conf": "passwd: files ldap\ngroup: files\n"}), ALICE, ALICE, "source 'ldap'"),
    (_db(etc={"nsswitch.conf": "passwd: files\ngroup: files sss\n"}), ALICE, ALICE, "source 'sss'"),
    (_db(etc={"nsswitch.conf": "passwd: files\npasswd: files\ngroup: files\n"}), ALICE, ALICE, "2 'passwd:' lines"),
    (_db(etc={"nsswitch.conf": "group: files\n"}), ALICE, ALICE, "0 'passwd:' lines"),
    (_db(etc={"nsswitch.conf": "passwd: files [NOTFOUND=return] ldap\ngroup: files\n"}), ALICE, ALICE,
     "action item"),
    (_db(etc={"nsswitch.conf": "passwd:\ngroup: files\n"}), ALICE, ALICE, "names no source"),
    (_db(etc={"nsswitch.conf": "passwd: compat\ngroup: files\n",
              "passwd": "alice:x:12345:12345::/h:/bin/sh\n+::::::\n"}), ALICE, ALICE, "NIS +/- entries"),
    (_db(etc={"nsswitch.conf": "passwd: compat\npasswd_compat: nis\ngroup: files\n", "passwd": ""}), ALICE, ALICE,
     "'passwd_compat:' line"),
    (_db(etc={"nsswitch.conf": "passwd: compat\ngroup: files\n"}), ALICE, ALICE, "/etc/passwd cannot be read"),
    (_db(nscd=True), ALICE, ALICE, "nscd runs"),
    (_db(accounts=(Account("alice", 70000, 70000),), groups=(Group("alice", 70000, ()),)), 70000, 70000,
     f"outside 1-{SYSTEMD_REGULAR_MAX}"),
])
def test_every_condition_refuses_when_it_fails(db: GroupDatabase, uid: int, gid: int, reason: str) -> None:
    problem = private_group_problem(uid, gid, db)
    assert problem is not None and reason in problem, problem


def test_compat_without_nis_entries_and_files_alone_are_local() -> None:
    etc = {"nsswitch.conf": "passwd: compat\ngroup: compat\n", "passwd": "alice:x:12345:12345::/h:/bin/sh\n",
           "group": "alice:x:12345:\n"}
    assert private_group_problem(ALICE, ALICE, _db(etc=etc)) is None
    # Without systemd among the sources, an id above systemd's regular range is fine.
    files = {"nsswitch.conf": "passwd: files\ngroup: files\n"}
    high = _db(accounts=(Account("alice", 70000, 70000),), groups=(Group("alice", 70000, ()),), etc=files)
    assert private_group_problem(70000, 70000, high) is None


def test_the_system_database_answers_for_root() -> None:
    # The tests run as root (CI) or as a user: either way the real lookups run without error.
    db = system_database()
    assert private_group_problem(0, 0, db) == "root's directories never get the private-group exception"
    uid = os.geteuid()
    assert isinstance(db.accounts(), list) and (uid == 0 or db.account(uid) is not None)


@pytest.fixture
def alice_tree(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``tmp_path/home`` owned by the made-up uid ALICE, group ALICE, mode 0775, seen as ALICE."""
    if os.geteuid() != 0:
        pytest.skip("giving a directory to another uid needs root")
    home = tmp_path / "home"
    home.mkdir()
    os.chown(home, ALICE, ALICE)
    os.chmod(home, 0o775)
    monkeypatch.setattr(_cache.os, "geteuid", lambda: ALICE)
    return home


def test_the_cache_accepts_a_group_writable_ancestor_only_in_a_private_group(
        alice_tree: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = alice_tree / ".cache" / "cbfverify"
    monkeypatch.setattr(_cache, "_GROUP_DATABASE", _db())
    assert _cache.check_ancestors(target) is None
    # The same directory in a group someone else is in: refused, with the reason.
    shared = replace(_db(), group=lambda gid: Group("alice", ALICE, ("bob",)))
    monkeypatch.setattr(_cache, "_GROUP_DATABASE", shared)
    problem = _cache.check_ancestors(target) or ""
    assert f"{alice_tree}, an ancestor of {target}, is writable by group or others" in problem
    assert "lists other members (bob)" in problem
    # World-writable: refused even in a private group.
    monkeypatch.setattr(_cache, "_GROUP_DATABASE", _db())
    os.chmod(alice_tree, 0o777)
    assert "mode 0777" in (_cache.check_ancestors(target) or "")
    # Group-writable but owned by root: never the exception (root-owned directories keep the plain rule).
    os.chmod(alice_tree, 0o775)
    os.chown(alice_tree, 0, ALICE)
    assert "mode 0775" in (_cache.check_ancestors(target) or "")
    assert stat.S_IMODE(os.lstat(alice_tree).st_mode) == 0o775
