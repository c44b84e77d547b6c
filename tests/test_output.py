"""cbfverify.output: paths checked before the work, atomic writes, '-' = stdout, reproducible figures."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest

from cbfverify import output
from cbfverify.errors import InvalidArgument, OutputPathError


def _file(path: Path) -> Path:
    path.write_text("")
    return path


def test_output_path_error_is_an_invalid_argument() -> None:
    assert issubclass(OutputPathError, InvalidArgument) and issubclass(OutputPathError, ValueError)


def test_dash_is_stdout_and_a_good_path_is_returned(tmp_path: Path) -> None:
    assert output.check_output_path("-", "--json") is None
    assert output.check_output_path(tmp_path / "r.json", "--json") == tmp_path / "r.json"
    with pytest.raises(OutputPathError, match="--figure '-'"):
        output.check_output_path("-", "--figure", stdout=False)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda t: t / "missing" / "r.json", "folder .* does not exist"),
        (lambda t: t, "is a directory"),
        (lambda t: Path("/dev/full"), "not a regular file"),
        (lambda t: Path("/proc/r.json"), "device or process file"),
        # A folder not even root may write (sysfs), for the write probe itself.
        pytest.param(lambda t: Path("/sys/r.json"), "not writable",
                     marks=pytest.mark.skipif(not Path("/sys").is_dir(), reason="no /sys")),
        (lambda t: _file(t / "f") / "r.json", "is not a folder"),
    ],
)
def test_unusable_paths_raise_naming_option_and_path(tmp_path: Path, make, match: str) -> None:  # type: ignore[no-untyped-def]
    path = make(tmp_path)
    with pytest.raises(OutputPathError, match=match) as e:
        output.check_output_path(path, "--json")
    assert str(e.value).startswith("--json ") and str(path) in str(e.value)
    assert "\n" not in str(e.value)


def test_create_parent_where_documented(tmp_path: Path) -> None:
    p = tmp_path / "a" / "b" / "fig.png"
    assert output.check_output_path(p, "--figure", create_parent=True) == p and p.parent.is_dir()


def test_check_output_dir(tmp_path: Path) -> None:
    d = output.check_output_dir(tmp_path / "new" / "dir", "--out")
    assert d.is_dir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputPathError, match="--out .* not a directory"):
        output.check_output_dir(tmp_path / "file", "--out")
    with pytest.raises(OutputPathError, match="not writable|cannot create"):
        output.check_output_dir("/proc/cbfverify-out", "--out")
    # The probe leaves nothing behind.
    assert list(d.iterdir()) == []


def test_write_text_is_atomic_and_keeps_the_old_file_on_failure(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    target = tmp_path / "r.json"
    output.write_text(target, '{"old": true}\n', option="--json")
    assert target.read_text() == '{"old": true}\n'

    def full_disk(src, dst):  # type: ignore[no-untyped-def]
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OutputPathError, match="--json .*No space left"):
        output.write_text(target, '{"new": ' + "1" * 100_000 + "}\n", option="--json")
    assert target.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no temporary left


def test_interrupt_during_a_write_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "a.npz"
    target.write_bytes(b"previous")
    with pytest.raises(KeyboardInterrupt), output.atomic_path(target) as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt
    assert target.read_bytes() == b"previous" and sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_new_file_permissions_follow_the_umask(tmp_path: Path) -> None:
    mask = os.umask(0o022)
    try:
        output.write_text(tmp_path / "r.md", "x", option="--markdown")
    finally:
        os.umask(mask)
    assert (tmp_path / "r.md").stat().st_mode & 0o777 == 0o644


def test_write_text_dash_writes_stdout(tmp_path: Path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    assert output.write_text("-", "hello\n", option="--json") is None
    assert capsys.readouterr().out == "hello\n" and not (tmp_path / "-").exists()


def _figure():  # type: ignore[no-untyped-def]
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3, 2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    x = np.linspace(0, 1, 50)
    ax.plot(x, x**2, label="x^2")
    ax.fill_between(x, 0, x)  # clip paths: the ids matplotlib salts at random by default
    ax.set_xlabel("x [m]")
    ax.legend()
    return fig


@pytest.mark.parametrize("fmt", ["svg", "png"])
def test_save_figure_is_byte_reproducible(tmp_path: Path, fmt: str) -> None:
    a, b = tmp_path / f"a.{fmt}", tmp_path / f"b.{fmt}"
    output.save_figure(_figure(), a)
    output.save_figure(_figure(), b)
    assert a.read_bytes() == b.read_bytes()
    if fmt == "svg":
        text = a.read_text()
        assert "<dc:date>" not in text and "clip-path" in text


def test_plain_savefig_is_not_reproducible(tmp_path: Path) -> None:
    # The failure save_figure prevents: without the fixed salt the SVG ids differ between runs.
    a, b = tmp_path / "a.svg", tmp_path / "b.svg"
    _figure().savefig(a, metadata={"Date": None})
    _figure().savefig(b, metadata={"Date": None})
    assert a.read_bytes() != b.read_bytes()


def test_save_npz_round_trips_and_is_byte_reproducible(tmp_path: Path) -> None:
    arrays = {"x": np.linspace(0, 1, 7), "mask": np.array([[True, False]]), "slice": np.array("position")}
    a = output.save_npz(tmp_path / "a", arrays)
    assert a.name == "a.npz"
    b = output.save_npz(tmp_path / "b.npz", arrays)
    assert a.read_bytes() == b.read_bytes()
    with np.load(a) as data:
        assert sorted(data.files) == ["mask", "slice", "x"]
        assert np.array_equal(data["x"], arrays["x"]) and data["mask"].dtype == bool
        assert str(data["slice"]) == "position"
    with pytest.raises(ValueError):
        output.save_npz(tmp_path / "c.npz", {"o": np.array([object()])})
    assert not (tmp_path / "c.npz").exists()


def test_a_map_svg_and_npz_regenerate_to_the_same_bytes(tmp_path: Path) -> None:
    from cbfverify.maps import MapSpec, compute_map, render_map

    spec = MapSpec(resolution=8, velocity=(3.0, 0.0))
    for run in ("a", "b"):
        m = compute_map(spec)
        render_map(m, tmp_path / run, formats=("svg",))
        m.save_npz(tmp_path / f"{run}.npz")
    for ext in ("svg", "npz"):
        assert (tmp_path / f"a.{ext}").read_bytes() == (tmp_path / f"b.{ext}").read_bytes(), ext


@pytest.mark.slow
def test_regenerating_the_tracked_figures_gives_the_tracked_bytes(tmp_path: Path) -> None:
    # Regenerating docs/img leaves git clean: Figures 1-3 rebuilt into a temporary folder equal
    # the tracked files byte for byte (same matplotlib and freetype as the ones that made them).
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, str(root / "analyses" / "figures_1_3.py"), "--out", str(tmp_path)], check=True,
                   capture_output=True, timeout=600)
    for name in ("fig1_trajectories", "fig2_control_norms", "fig3_barrier"):
        for ext in ("svg", "png"):
            assert (tmp_path / f"{name}.{ext}").read_bytes() == (root / "docs" / "img" / f"{name}.{ext}").read_bytes()


def test_counted_is_singular_for_one() -> None:
    from cbfverify.output import counted

    assert [counted(n, "obstacle") for n in (0, 1, 2, 12000)] == ["0 obstacles", "1 obstacle", "2 obstacles",
                                                                   "12,000 obstacles"]


def test_a_closed_pipe_is_noticed_on_a_large_write() -> None:
    # `cbfverify montecarlo --csv - | head -c 100` exited 0 with its output cut: CPython's buffered
    # writer lost the EPIPE of a large write. Through the descriptor it is a BrokenPipeError (-> 141).
    import subprocess
    import sys as _sys

    code = ("import sys\nfrom cbfverify.output import write_text\n"
            "try:\n    write_text('-', 'x' * 10_000_000)\nexcept BrokenPipeError:\n    sys.exit(41)\n")
    res = subprocess.run(f"{_sys.executable} -c \"{code}\" | head -c 10 > /dev/null; exit ${{PIPESTATUS[0]}}",
                         shell=True, executable="/bin/bash", capture_output=True, timeout=120)
    assert res.returncode == 41, res.stderr


# ---- staged_dir: the swap is all or nothing ----------------------------------------------------------------

def _tree(d: Path) -> dict[str, bytes | str]:
    """``d``'s entries: a file's bytes, ``"dir"`` for a directory (a staging directory shows by its name)."""
    return {p.name: "dir" if p.is_dir() else p.read_bytes() for p in sorted(d.iterdir())}


def _previous_run(d: Path) -> dict[str, bytes | str]:
    # The review's case: a.txt and b.txt of a previous run (b.txt is stale for this one), and a
    # directory where this run writes sweep.json.
    (d / "a.txt").write_text("old a")
    (d / "b.txt").write_text("old b")
    (d / "sweep.json").mkdir()
    (d / "mine.txt").write_text("the user's")
    return _tree(d)


def _this_run(stage: Path) -> None:
    for name in ("a.txt", "sweep.json", "z.txt"):
        (stage / name).write_text(f"new {name}")


def test_staged_dir_refuses_a_directory_in_the_way_before_any_rename(tmp_path: Path) -> None:
    # The rename loop raised at sweep.json ("Is a directory"), after a.txt was replaced: out held
    # the new a.txt, the old stale b.txt, no z.txt, and the error did not name the file.
    before = _previous_run(tmp_path)
    with pytest.raises(OutputPathError, match=r"--out .*'sweep\.json' is a directory.*nothing was changed"):
        with output.staged_dir(tmp_path, ("a.txt", "b.txt", "sweep.json", "z.txt"), option="--out") as stage:
            _this_run(stage)
    assert _tree(tmp_path) == before  # no new file, b.txt kept, no staging directory


def test_staged_dir_refuses_another_users_file_in_a_sticky_directory(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # Renaming over (or removing) another user's file in a sticky directory not ours is EPERM: checked
    # first. Run as another uid than the files' owner (the test may run as root, who is exempt).
    (tmp_path / "a.txt").write_text("the user's")  # not this command's: never checked nor touched
    (tmp_path / "b.txt").write_text("old b")
    before = _tree(tmp_path)
    tmp_path.chmod(0o1777)
    monkeypatch.setattr(os, "geteuid", lambda: os.stat(tmp_path).st_uid + 4321)
    with pytest.raises(OutputPathError, match=r"'b\.txt' belongs to another user in a sticky directory"):
        with output.staged_dir(tmp_path, ("b.txt", "z.txt")) as stage:
            (stage / "z.txt").write_text("new")  # b.txt is stale: its removal is refused as a replacement is
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("hard_links", [True, False])
def test_staged_dir_undoes_its_renames_when_the_system_refuses_one(tmp_path: Path, monkeypatch,  # type: ignore[no-untyped-def]
                                                                    hard_links: bool) -> None:
    # A failure the checks cannot foresee (EPERM of an immutable file, EIO) in the middle of the step:
    # the renames made are undone, out holds the previous run's files, the error names the file.
    (tmp_path / "a.txt").write_text("old a")
    (tmp_path / "b.txt").write_text("old b")
    (tmp_path / "mine.txt").write_text("the user's")
    before = _tree(tmp_path)
    real = os.replace

    def refuse_z(src, dst):  # type: ignore[no-untyped-def]
        if Path(dst) == tmp_path / "z.txt":  # the last file put in place, after a.txt and b.txt's removal
            raise OSError(errno.EPERM, "Operation not permitted")
        return real(src, dst)

    def no_link(*args, **kw):  # type: ignore[no-untyped-def]
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "replace", refuse_z)
    if not hard_links:  # the previous files are moved aside instead of linked
        monkeypatch.setattr(os, "link", no_link)
    with pytest.raises(OutputPathError, match=r"cannot put 'z\.txt' in place \(Operation not permitted\); "
                                              r"nothing was changed"):
        with output.staged_dir(tmp_path, ("a.txt", "b.txt", "z.txt")) as stage:
            (stage / "a.txt").write_text("new a")
            (stage / "c.txt").write_text("new c")
            (stage / "z.txt").write_text("new z")
    assert _tree(tmp_path) == before


def test_staged_dir_names_what_it_could_not_restore_and_keeps_it(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "a.txt").write_text("old a")
    real = os.replace

    def broken(src, dst):  # type: ignore[no-untyped-def]
        if Path(dst).name == "z.txt" or Path(src).parent.name.startswith(".previous-"):
            raise OSError(errno.EIO, "Input/output error")  # the step, then its undoing, fail
        return real(src, dst)

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OutputPathError, match=r"could not restore 'a\.txt': their previous versions are in") as e:
        with output.staged_dir(tmp_path, ("a.txt", "z.txt")) as stage:
            (stage / "a.txt").write_text("new a")
            (stage / "z.txt").write_text("new z")
    kept = str(e.value).rsplit(" are in ", 1)[1].strip("'")
    assert (Path(kept) / "a.txt").read_text() == "old a"  # the previous version, not deleted
    assert Path(kept).parent.name.startswith(output.STAGING_PREFIX)


# ---- symbolic links (a review: the link itself was replaced, /dev/stdout among them) ----------------

def test_a_link_is_written_through_and_stays_a_link(tmp_path: Path) -> None:
    from cbfverify.output import check_output_path, write_text

    target = tmp_path / "target.json"
    target.write_text('{"old": 1}\n')
    link = tmp_path / "link.json"
    link.symlink_to("target.json")
    assert check_output_path(link, "--json") == link  # the name given; writes go through it
    write_text(link, "new\n", option="--json")
    assert link.is_symlink() and os.readlink(link) == "target.json"
    assert target.read_text() == "new\n"
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to("created.json")
    write_text(dangling, "made\n", option="--json")
    assert dangling.is_symlink() and (tmp_path / "created.json").read_text() == "made\n"


def test_links_into_dev_or_proc_and_link_loops_are_refused(tmp_path: Path) -> None:
    from cbfverify.errors import OutputPathError
    from cbfverify.output import check_output_path

    (tmp_path / "null.json").symlink_to("/dev/null")
    (tmp_path / "a").symlink_to("b")
    (tmp_path / "b").symlink_to("a")
    for path, match in (("/dev/stdout", "use '-' for standard output"), (tmp_path / "null.json", "/dev/null"),
                        ("/proc/self/fd/1", "device or process file"), (tmp_path / "a", "loop of symbolic links")):
        with pytest.raises(OutputPathError, match=match):
            check_output_path(path, "--json")
    if Path("/dev/shm").is_dir() and os.access("/dev/shm", os.W_OK):  # tmpfs: ordinary files, accepted
        assert check_output_path("/dev/shm/cbfverify-test-report.json", "--json") is not None
