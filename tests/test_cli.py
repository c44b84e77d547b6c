from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cbfverify import __version__, verify
from cbfverify.cli import main
from cbfverify.cli._common import ExitStatus


def test_version_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and __version__ in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "verify" in capsys.readouterr().out
    assert main([]) == 2


def test_verify_reference_writes_reports(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["verify", "--quick", "--check", "reference", "--no-progress", "--seed", "5",
               "--json", str(tmp_path / "r.json"), "--markdown", str(tmp_path / "r.md")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "ref-filter" in out and "confirmed" in out
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["seed"] == 5 and {c["id"] for c in data["claims"]} >= {"ref-filter", "ref-scalar"}
    assert (tmp_path / "r.md").read_text().startswith("# cbfverify")


@pytest.mark.parametrize("argv", [["verify", "--seed", "-1"], ["verify", "--states", "0"], ["verify", "--lam", "nan"],
                                  ["verify", "--bogus"], ["nope"]])
def test_bad_usage_exits_2(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2


def test_invalid_params_are_a_message_not_a_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["verify", "--quick", "--check", "reference", "--lam", "-1"]) == 2
    err = capsys.readouterr().err
    assert "lam=-1.0" in err and "Traceback" not in err


def test_console_script_module_entry() -> None:
    done = subprocess.run([sys.executable, "-m", "cbfverify", "--version"], capture_output=True, text=True, check=True)
    assert __version__ in done.stdout


# ---- exit statuses: one mapping for every subcommand ---------------------------------------------

QUICK_VERIFY = ["verify", "--quick", "--check", "sat-bound", "--no-progress"]


def test_the_parser_imports_no_monte_carlo_statistics() -> None:
    # Every command's --help builds the whole parser; the Monte Carlo package's names load on first
    # use (cbfverify.montecarlo.__getattr__), so the parser's defaults, read from its protocol,
    # do not pull in scipy's statistics and integrators (about 1 s of start-up, measured with
    # `python -X importtime -c "from cbfverify.cli import build_parser; build_parser()"`).
    code = ("import sys\nfrom cbfverify.cli import build_parser\nbuild_parser()\n"
            "print(sorted(m for m in ('scipy.stats', 'scipy.integrate', 'cbfverify.montecarlo.statistics',"
            " 'cbfverify.montecarlo.experiment') if m in sys.modules))\n"
            "import cbfverify.montecarlo as mc\nmc.run_study\n"
            "print('cbfverify.montecarlo.study' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:2] == ["[]", "True"]


def test_the_monte_carlo_package_resolves_every_name_it_exports() -> None:
    import cbfverify.montecarlo as mc

    names = [*mc.__all__, "_classify", "_advance", "_generic_step", "_min_h"]
    assert sorted(mc._WHERE) == sorted(names)
    for name in names:
        obj = getattr(mc, name)
        assert getattr(importlib.import_module(f"cbfverify.montecarlo.{mc._WHERE[name]}"), name) is obj
    assert set(names) <= set(dir(mc))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mc.nope  # noqa: B018


def test_exit_status_numbers_are_the_documented_ones() -> None:
    assert [int(s) for s in ExitStatus] == [0, 1, 2, 3, 4, 130, 141]
    assert (ExitStatus.OK, ExitStatus.FAILED, ExitStatus.USAGE, ExitStatus.INTERNAL) == (0, 1, 2, 3)


def _never_run(*args, **kwargs):  # type: ignore[no-untyped-def]
    raise AssertionError("the computation started before the output path was checked")


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["verify", "--json", "{tmp}/missing/r.json"], "--json"),
        (["verify", "--markdown", "{tmp}"], "--markdown"),
        (["verify", "--json", "/dev/full"], "--json"),
        (["verify", "--json", "/proc/r.json"], "--json"),
        (["verify", "--json", "-", "--markdown", "-"], "standard output"),
        (["montecarlo", "--csv", "{tmp}/missing/t.csv"], "--csv"),
        (["montecarlo", "--json", "{tmp}/missing/m.json"], "--json"),
        (["montecarlo", "--figures", "{tmp}/file"], "--figures"),
        (["bench", "--json", "{tmp}/missing/b.json"], "--json"),
        (["bench", "--figure", "{tmp}/fig.txt"], "--figure"),
        (["intersample", "--p", "-2", "0", "--v", "1", "0", "--u", "0", "0", "--dt", "0.1", "--json", "{tmp}"],
         "--json"),
        (["feasibility-map", "--out", "{tmp}/file"], "--out"),
    ],
)
def test_unusable_output_paths_exit_2_before_any_work(argv: list[str], needle: str, tmp_path: Path, monkeypatch,
                                                      capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify import bench, intersample, maps
    from cbfverify import montecarlo as mc

    (tmp_path / "file").write_text("x")
    for mod, name in ((verify, "run"), (mc, "run_study"), (bench, "run_bench"), (maps, "compute_map")):
        monkeypatch.setattr(mod, name, _never_run)
    monkeypatch.setattr("cbfverify.cli.intersample.intersample_report", _never_run)
    assert intersample  # imported for the patch target's module
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert rc == ExitStatus.USAGE, err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_json_dash_is_stdout_and_the_table_goes_to_stderr(tmp_path: Path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    assert main([*QUICK_VERIFY, "--json", "-"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["claims"][0]["id"] == "sat-bound"
    assert "sat-bound" in cap.err and not (tmp_path / "-").exists()


def test_wide_keeps_the_full_evidence(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main([*QUICK_VERIFY, "--wide"]) == 0
    wide = capsys.readouterr().out
    assert "…" not in wide


def test_internal_error_is_one_line_and_exit_3_traceback_with_debug(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    def crash(ctx, *, select=None):  # type: ignore[no-untyped-def]
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(verify, "run", crash)
    monkeypatch.delenv("CBFVERIFY_DEBUG", raising=False)
    assert main(QUICK_VERIFY) == ExitStatus.INTERNAL
    err = capsys.readouterr().err
    assert "internal error" in err and "ZeroDivisionError: a bug" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert main([*QUICK_VERIFY, "--debug"]) == ExitStatus.INTERNAL
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv("CBFVERIFY_DEBUG", "1")
    assert main(QUICK_VERIFY) == ExitStatus.INTERNAL
    assert "Traceback" in capsys.readouterr().err


@pytest.mark.parametrize("note", ["   ", "\n"])
def test_internal_error_names_the_exception_when_its_last_line_is_blank(monkeypatch, capsys, note) -> None:  # type: ignore[no-untyped-def]
    # An exception whose formatted last line is blank (a note of spaces, an exception group) had
    # printed "internal error, a bug in cbfverify:" and nothing after it.
    def crash(ctx, *, select=None):  # type: ignore[no-untyped-def]
        err = ZeroDivisionError("a bug")
        err.add_note(note)
        raise err

    monkeypatch.setattr(verify, "run", crash)
    monkeypatch.delenv("CBFVERIFY_DEBUG", raising=False)
    assert main(QUICK_VERIFY) == ExitStatus.INTERNAL
    assert "a bug in cbfverify: ZeroDivisionError: a bug (rerun" in capsys.readouterr().err


def test_crashed_check_exits_3(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    def crashing(ctx):  # type: ignore[no-untyped-def]
        raise RuntimeError("boom")

    monkeypatch.setitem(verify._REGISTRY, "zz-crash", verify.CheckSpec("zz-crash", crashing, 999, "crashes"))
    assert main(["verify", "--quick", "--check", "zz-crash", "--no-progress"]) == ExitStatus.INTERNAL
    assert "zz-crash: RuntimeError: boom" in capsys.readouterr().out


def _interrupting(kind: str):  # type: ignore[no-untyped-def]
    def check(ctx):  # type: ignore[no-untyped-def]
        if kind == "sigterm":
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler raises at the next bytecode boundary
                pass
        raise KeyboardInterrupt

    return check


@pytest.mark.parametrize("kind", ["ctrl-c", "sigterm"])
def test_interrupt_writes_the_finished_rows_marked_interrupted(kind: str, tmp_path: Path, monkeypatch,
                                                              capsys) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setitem(verify._REGISTRY, "zz-stop", verify.CheckSpec("zz-stop", _interrupting(kind), 999, "stops"))
    (tmp_path / "r.json").write_text("previous")
    rc = main([*QUICK_VERIFY, "--check", "zz-stop", "--json", str(tmp_path / "r.json"),
               "--markdown", str(tmp_path / "r.md")])
    assert rc == ExitStatus.INTERRUPTED == 130
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["interrupted"] is True and [c["id"] for c in data["claims"]] == ["sat-bound"]
    assert "interrupted" in (tmp_path / "r.md").read_text()
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted after 1 rows" in err
    assert signal.getsignal(signal.SIGTERM) is not None  # restored (not left raising in the test process)


def test_interrupt_outside_verify_is_one_line_and_130(tmp_path: Path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify import maps

    def stop(spec, **kwargs):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(maps, "compute_map", stop)
    monkeypatch.setattr(maps, "npz_size_estimate", lambda spec: 0)
    rc = main(["feasibility-map", "--out", str(tmp_path / "maps")])
    assert rc == 130
    assert capsys.readouterr().err.strip() == "cbfverify feasibility-map: interrupted"


def test_closed_pipe_ends_quietly(tmp_path: Path) -> None:
    # The reader goes away before the report is written: no BrokenPipeError traceback.
    argv = ["intersample", "--p", "-2", "0", "--v", "1", "0", "--u", "0", "0", "--dt", "0.1", "--json", "-"]
    proc = subprocess.Popen([sys.executable, "-m", "cbfverify", *argv], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=300) == ExitStatus.PIPE_CLOSED, err
    assert "Traceback" not in err and "BrokenPipe" not in err


def test_no_hypothesis_folder_in_the_working_directory(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "HYPOTHESIS_STORAGE_DIRECTORY"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    work = tmp_path / "work"
    work.mkdir()
    done = subprocess.run([sys.executable, "-m", "cbfverify", *QUICK_VERIFY], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert list(work.iterdir()) == []
    # Whatever hypothesis stores goes to the user cache directory. (Its constants cache, written when
    # it scanned the loaded modules for constants, was the one file a verify run made; our searches
    # now run with that pool pinned empty, strategies.pinned_constants, so it writes nothing.)
    stored = tmp_path / "cache" / "cbfverify" / "hypothesis"
    assert not stored.exists() or stored.is_dir()


# ---- the other subcommands' outputs ---------------------------------------------------------------

def test_montecarlo_csv_to_stdout_and_figures_dir(tmp_path: Path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    rc = main(["montecarlo", "--trials", "40", "--readings", "none", "--no-attribution", "--no-progress",
               "--csv", "-", "--json", "m.json"])
    assert rc in (ExitStatus.OK, ExitStatus.FAILED)
    cap = capsys.readouterr()
    lines = cap.out.strip().splitlines()
    assert lines[0].startswith("trial,") and len(lines) == 41 and not (tmp_path / "-").exists()
    assert json.loads((tmp_path / "m.json").read_text())["protocol"]["dt"] == 0.01


def test_bench_figure_directory_gets_a_file_inside(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    d = tmp_path / "figs"
    rc = main(["bench", "--methods", "closed-form-python", "--calls", "20", "--batches", "3", "--min-seconds", "0",
               "--no-progress", "--figure", f"{d}/", "--json", str(tmp_path / "b.json")])
    assert rc == 0
    assert (d / "latency.png").is_file() and (d / "latency.npz").is_file() and not Path(f"{d}.png").exists()
    assert f"figure: {d / 'latency.png'}" in capsys.readouterr().err
    with np.load(d / "latency.npz") as data:
        assert data["closed-form-python"].size >= 20


def test_feasibility_map_no_npz_and_size_warning(tmp_path: Path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify import maps

    out = tmp_path / "m"
    assert main(["feasibility-map", "--resolution", "12", "--no-svg", "--no-npz", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["map_position.png"]
    assert "warning" not in capsys.readouterr().err
    monkeypatch.setattr(maps, "npz_size_estimate", lambda spec: 250 * 10**6)
    monkeypatch.setattr(maps, "render_map", lambda *a, **k: [])
    assert main(["feasibility-map", "--resolution", "12", "--no-svg", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning: the .npz will hold about 250 MB" in err and "--no-npz" in err


def test_npz_size_estimate_counts_the_arrays(tmp_path: Path) -> None:
    from cbfverify import maps

    spec = maps.MapSpec(resolution=(30, 20))
    path = maps.compute_map(spec).save_npz(tmp_path / "m.npz")
    with np.load(path) as data:
        raw = sum(data[k].nbytes for k in data.files)
    est = maps.npz_size_estimate(spec)
    assert raw <= est <= raw + 64 * 30  # the axes counted at full length; strings as on the small map
    assert est > path.stat().st_size  # the estimate is the size before compression
    assert maps.npz_size_estimate(maps.MapSpec(resolution=5000)) > 100 * 2**20  # the README's warning case


def test_verification_error_is_one_line_and_exit_1(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.errors import SolverError, VerificationError

    def cannot(ctx, *, select=None):  # type: ignore[no-untyped-def]
        raise VerificationError("the check could not be carried out")

    monkeypatch.setattr(verify, "run", cannot)
    assert main(QUICK_VERIFY) == ExitStatus.FAILED
    err = capsys.readouterr().err
    assert err.strip() == "cbfverify verify: error: the check could not be carried out"

    def solver(ctx, *, select=None):  # type: ignore[no-untyped-def]
        raise SolverError("osqp failed")

    monkeypatch.setattr(verify, "run", solver)
    assert main(QUICK_VERIFY) == ExitStatus.INTERNAL


def test_progress_bars_show_in_a_notebook_kernel(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import types

    from cbfverify.progress import Progress, in_notebook

    class Shell:
        config: dict[str, dict[str, object]] = {"IPKernelApp": {}}

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    monkeypatch.delitem(sys.modules, "IPython", raising=False)
    assert not in_notebook() and not Progress().active
    fake = types.ModuleType("IPython")
    fake.get_ipython = lambda: Shell()  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "IPython", fake)
    assert in_notebook() and Progress().active and not Progress(enabled=False).active
    fake.get_ipython = lambda: None  # type: ignore[attr-defined]  # plain IPython terminal, no kernel
    assert not in_notebook()


@pytest.mark.parametrize("option", [["--obstacle-center", "5", "5"], ["--obstacle-radius", "3"],
                                    ["--obstacle-center", "5", "5", "--obstacle-radius", "3"]])
def test_check_scene_rejects_the_single_obstacle_options(option: list[str], tmp_path: Path, monkeypatch,  # type: ignore[no-untyped-def]
                                                         capsys) -> None:
    # With --scene the file gives the obstacles; --obstacle-center/--obstacle-radius were silently ignored.
    from cbfverify import conformance
    from cbfverify.params import FilterParams

    monkeypatch.setattr(conformance, "check_filter", _never_run)
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"obstacles": [{"center": [0, 0], "radius": 1.0}]}))
    base = ["check", "tests.test_conformance_model:scene_exact", "--scene", str(scene), "--in-process"]
    assert main([*base, *option]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "--scene" in err and all(o in err for o in option if o.startswith("--"))
    assert "Traceback" not in err
    # The defaults given explicitly are not a conflict: the check runs, on the scene's obstacles.
    calls: list[dict[str, object]] = []

    def record(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(kwargs)
        raise KeyboardInterrupt  # stop there: what was asked for is all this test looks at

    monkeypatch.setattr(conformance, "check_filter", record)
    d = FilterParams()
    explicit = ["--obstacle-center", *map(repr, d.obstacle_center), "--obstacle-radius", repr(d.obstacle_radius)]
    assert main([*base, *explicit]) == ExitStatus.INTERRUPTED
    assert len(calls) == 1 and len(calls[0]["problem"].obstacles) == 1  # type: ignore[attr-defined]


@pytest.mark.parametrize(("extra", "message"), [
    (["--in-process", "--timeout", "5"], "--in-process runs the filter without a timeout; --timeout would be ignored"),
    (["--input-box", "1e308", "1e308"], r"input_box=\(1e\+308, 1e\+308\) \(--input-box\) must lie in \[1e-60, 1e60\]"),
])
def test_check_refuses_options_it_would_ignore_or_cannot_solve(extra: list[str], message: str, capsys) -> None:  # type: ignore[no-untyped-def]
    # A review: --timeout with --in-process was ignored silently (and --min-states without --budget,
    # which now sets a full sweep's minimum sample: tests/test_conformance.py);
    # an input box beyond cbfverify.multi's domain was named by the solver's internals (extra_a, extra_b).
    import re

    status = main(["check", "cbfverify:safety_filter", "--states", "300", "--no-progress", *extra])
    assert status == ExitStatus.USAGE and re.search(message, capsys.readouterr().err)


def test_verify_off_table_i_with_undecided_self_checks_exits_0_and_says_so(capsys) -> None:  # type: ignore[no-untyped-def]
    # A review: under parameters whose domain holds none of the sample, sd-margin-sound crashed and
    # then exited 3 ("a bug in cbfverify") for its rows without evidence; they are undecided.
    status = main(["verify", "--quick", "--no-progress", "--check", "sd-margin-sound", "--lam", "50", "--u-max", "1e-3",
                   "--eps", "1e-3", "--obstacle-radius", "1e3", "--obstacle-center", "1e4", "-1e4"])
    err = capsys.readouterr().err
    assert status == ExitStatus.OK
    assert ("self-check(s) undecided under these parameters (inconclusive, not failed): "
            "sd-margin-sound-bgp-lemma2") in err


def test_verify_json_and_markdown_on_one_file_are_refused(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "same.out"
    assert main([*QUICK_VERIFY, "--json", str(out), "--markdown", str(tmp_path / "." / "same.out")]) == 2
    assert "--json and --markdown name the same file" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize(("text", "value"), [("-2e0", -2.0), ("-2.5E-1", -0.25), ("-.5e1", -5.0), ("-3", -3.0)])
def test_a_negative_number_in_exponent_form_is_a_value_not_an_option(text: str, value: float) -> None:
    from cbfverify.cli import build_parser

    args = build_parser().parse_args(["intersample", "--p", text, "0", "--v", "1", "0", "--u", "0", "0",
                                      "--dt", "0.01"])
    assert args.p == [value, 0.0]


def test_a_negative_non_finite_value_is_refused_by_its_option(capsys: pytest.CaptureFixture[str]) -> None:
    # -inf reaches the option's own type (one message naming it), not "expected 2 arguments".
    with pytest.raises(SystemExit) as exc:
        main(["intersample", "--p", "-inf", "0", "--v", "1", "0", "--u", "0", "0", "--dt", "0.01"])
    assert exc.value.code == 2
    assert "'-inf' must be finite" in capsys.readouterr().err


@pytest.mark.parametrize("option", [["--figure", "x.png"], ["--sides", "12"], ["--methods", "osqp-warm"],
                                    ["--calls", "5"], ["--obstacle-radius", "2"]])
def test_bench_obstacles_refuses_the_options_it_would_ignore(option: list[str], capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["bench", "--obstacles", "2", *option]) == ExitStatus.USAGE
    assert f"{option[0]} would be ignored" in capsys.readouterr().err


def test_a_crashed_check_prints_its_traceback_with_debug(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    def crashing(ctx):  # type: ignore[no-untyped-def]
        raise RuntimeError("boom" * 500)  # a long message: the ERROR line is cut, the traceback has it all

    monkeypatch.setitem(verify._REGISTRY, "zz-crash", verify.CheckSpec("zz-crash", crashing, 999, "crashes"))
    monkeypatch.delenv("CBFVERIFY_DEBUG", raising=False)
    argv = ["verify", "--quick", "--check", "zz-crash", "--no-progress"]
    assert main(argv) == ExitStatus.INTERNAL
    out = capsys.readouterr()
    assert "Traceback" not in out.err and "zz-crash: RuntimeError: boomboom" in out.out
    assert max(len(line) for line in out.out.splitlines() if "zz-crash: RuntimeError" in line) < 600
    assert main([*argv, "--debug"]) == ExitStatus.INTERNAL
    err = capsys.readouterr().err
    assert "check zz-crash crashed" in err and "Traceback" in err and "boom" * 500 in err
    assert "CBFVERIFY_DEBUG" not in os.environ  # --debug is for that command only


def test_a_refused_checkpoint_is_a_usage_error_not_a_toolkit_error(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    from cbfverify.errors import CheckpointError

    def refusing(ctx):  # type: ignore[no-untyped-def]
        raise CheckpointError("the checkpoint belongs to another run")

    monkeypatch.setitem(verify._REGISTRY, "zz-ck", verify.CheckSpec("zz-ck", refusing, 999, "refuses"))
    assert main(["verify", "--quick", "--check", "zz-ck", "--no-progress"]) == ExitStatus.USAGE
    out = capsys.readouterr()
    assert "belongs to another run" in out.err and "toolkit error" not in out.out + out.err


def test_verify_list_refuses_the_options_it_would_ignore(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["verify", "--list", "--check", "nosuch"]) == ExitStatus.USAGE
    assert "--check would be ignored" in capsys.readouterr().err
    assert main(["verify", "--list", "--json", str(tmp_path / "x.json")]) == ExitStatus.USAGE
    assert not (tmp_path / "x.json").exists()


def test_count_options_take_whole_exponent_literals_and_refuse_overflow(capsys) -> None:  # type: ignore[no-untyped-def]
    import argparse

    from cbfverify.cli._common import nonneg_int, positive_int

    assert nonneg_int("1e3") == 1000 and nonneg_int("0") == 0 and positive_int("2e5") == 200_000
    for bad in ("1e400", "1.5", "nan", "-1"):
        with pytest.raises(argparse.ArgumentTypeError):
            positive_int(bad)
        with pytest.raises(argparse.ArgumentTypeError):
            nonneg_int(bad)
    assert main(["verify", "--states", "1e30", "--no-progress"]) == ExitStatus.USAGE
    assert "MAX_STATES" in capsys.readouterr().err


def test_a_crash_inside_check_is_one_line_and_status_3_like_every_command(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    # check printed the whole traceback and its own wording; it now goes through the CLI's one handler.
    from cbfverify import conformance

    def boom(*a, **k):  # type: ignore[no-untyped-def]
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(conformance, "check_filter", boom)
    assert main(["check", "x:f", "--states", "10"]) == 3
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["cbfverify check: internal error, a bug in cbfverify: RuntimeError: simulated "
                                        "bug (rerun with --debug or CBFVERIFY_DEBUG=1 for the traceback)"]
    assert main(["--debug", "check", "x:f", "--states", "10"]) == 3
    assert "Traceback" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["verify", "--states", "0"], ["bogus"], ["intersample", "--p", "1"],
                                  ["certify-log", "x.csv", "--max-listed", "-1"], ["sweep", "--lam", "nan"]])
def test_a_usage_error_is_one_line_with_status_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    # argparse printed its whole usage block (6-10 lines) before the error; the README promises one line.
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "error:" in err and "--help" in err, err


def test_montecarlo_help_states_the_exit_rule_it_applies(capsys: pytest.CaptureFixture[str]) -> None:
    # --help said exit 0 "when Table II's rates are inside the intervals"; the command exits on
    # table_II_compatible (at 10^5 trials the nominal rate is compatible but not inside: exit 0).
    with pytest.raises(SystemExit):
        main(["montecarlo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "are compatible with ours" in text and "inside the intervals" not in text
    import inspect

    from cbfverify.cli import montecarlo as cli_mc

    assert 'verdicts()["table_II_compatible"]' in inspect.getsource(cli_mc)
    assert "not judged" in text


def test_montecarlo_off_the_papers_setting_is_not_judged(capsys: pytest.CaptureFixture[str]) -> None:
    # A review: at lam = 2 montecarlo printed "table-II no" and exited 1, where verify's table-II
    # row is "not judged" (the paper's counts are Table I's). Now null in the JSON, the reason on
    # the line, exit 0; the same for a changed protocol constant (dt), and Table I still judged.
    import json

    for extra in (["--lam", "2"], ["--dt", "0.02"]):
        code = main(["montecarlo", "--trials", "300", "--readings", "none", "--no-attribution", "--no-progress",
                     "--json", "-", *extra])
        cap = capsys.readouterr()
        doc = json.loads(cap.out)
        rd = doc["readings"][0]
        assert code == 0 and rd["table_II_compatible"] is None and rd["not_judged"], extra
        assert "not judged (not the paper's setting" in cap.err
    code = main(["montecarlo", "--trials", "300", "--readings", "none", "--no-attribution", "--no-progress",
                 "--json", "-"])
    rd = json.loads(capsys.readouterr().out)["readings"][0]
    assert rd["not_judged"] is None and isinstance(rd["table_II_compatible"], bool)


def _never_run(*args, **kwargs):  # type: ignore[no-untyped-def]
    raise AssertionError("the command started although its options are refused")


@pytest.mark.parametrize("checks", [["reference", "reference"], ["reference", "proofs-invariance", "reference"]])
def test_verify_refuses_a_check_named_twice_as_every_list_option(checks: list[str], monkeypatch,  # type: ignore[no-untyped-def]
                                                                 capsys) -> None:
    # --check reference --check reference ran the check once, silently; bench --obstacles and
    # check --stratum refuse a value listed twice with the same one line (cli._common.refuse_repeated).
    monkeypatch.setattr(verify, "run", _never_run)
    assert main(["verify", *(a for c in checks for a in ("--check", c)), "--no-progress"]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert f"--check {' '.join(checks)} lists a value twice: reference" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def _path_options() -> list[tuple[str, str]]:
    """(subcommand, option) of every option of type ``path_text`` (a positional by its metavar)."""
    from cbfverify.cli import build_parser
    from cbfverify.cli._common import path_text

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [(cmd, a.option_strings[0] if a.option_strings else str(a.metavar))
            for cmd, sp in sorted(sub.choices.items()) for a in sp._actions if a.type is path_text]


#: What each subcommand needs to parse at all (its required options and arguments).
_REQUIRED = {"intersample": ["--p", "0", "0", "--v", "1", "0", "--u", "0", "0", "--dt", "0.1"],
             "feasibility-map": ["--out", "out"], "sweep": ["--out", "out"], "certify-log": ["log.csv"]}


def test_every_file_and_directory_option_is_a_path_option() -> None:
    # A new path option without type=path_text would take '' for "no file" again.
    from cbfverify.cli import build_parser
    from cbfverify.cli._common import path_text

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    unmarked = [(cmd, a.dest) for cmd, sp in sub.choices.items() for a in sp._actions
                if a.metavar in ("PATH", "DIR", "FILE", "FILE.json") and a.type is not path_text]
    assert not unmarked
    assert {("verify", "--json"), ("verify", "--markdown"), ("verify", "--checkpoint"), ("certify-log", "FILE"),
            ("check", "--c-library"), ("montecarlo", "--scene"), ("sweep", "--out")} <= set(_path_options())


@pytest.mark.parametrize(("command", "option"), _path_options())
def test_an_empty_path_is_refused_for_every_path_option_of_every_command(command: str, option: str, tmp_path: Path,
                                                                         monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    # `verify --json ''` (and --markdown, intersample --json, certify-log --json/--plot, check --scene,
    # montecarlo --scene) took '' for "no file" and ran; one check now refuses it for every command.
    monkeypatch.chdir(tmp_path)
    for module in ("bench", "certify_log", "check", "feasibility_map", "intersample", "montecarlo", "sweep", "verify"):
        monkeypatch.setattr(importlib.import_module(f"cbfverify.cli.{module}"), "run", _never_run)
    required = [] if option in ("FILE", *_REQUIRED.get(command, [])[:1]) else _REQUIRED.get(command, [])
    argv = [command, *required, *([""] if option == "FILE" else [option, ""])]
    assert main(argv) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert err == f"cbfverify {command}: error: {option} '': empty path\n"
    assert not any(tmp_path.iterdir())  # nothing created, not even --out's directory


@pytest.mark.parametrize("argv, option", [
    (["montecarlo", "--scene", "a.json", "--scene", "b.json"], "--scene"),
    (["verify", "--quick", "--seed", "1", "--seed", "2"], "--seed"),
    (["feasibility-map", "--out", "m1", "--out", "m2"], "--out"),
    (["bench", "--obstacles", "8", "--obstacles", "2"], "--obstacles"),
    (["sweep", "--out", "s", "--trials", "10", "--trials", "20"], "--trials"),
])
def test_every_subcommand_refuses_a_single_valued_option_given_twice(
        argv: list[str], option: str, capsys: pytest.CaptureFixture[str], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    # argparse keeps the last value silently (`--scene a --scene b` ran on b alone): refused before
    # any work, one line, status 2, for every subcommand (cli._SingleValuedParser). In tmp_path:
    # without the refusal the commands run and write their outputs.
    monkeypatch.chdir(tmp_path)
    assert main(argv) == ExitStatus.USAGE
    err = capsys.readouterr().err.strip()
    assert f"{option} is given twice, give it once" in err and len(err.splitlines()) == 1


def test_every_subcommand_parser_keeps_repeated_values() -> None:
    # The mechanism is on every subcommand, including those added later.
    from cbfverify.cli import build_parser
    from cbfverify.cli._common import _StoreOnce

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        stores = [a for a in sp._actions if type(a) is argparse._StoreAction]
        assert not stores, f"{name}: {[a.option_strings for a in stores]} would keep the last value silently"
    assert any(isinstance(a, _StoreOnce) for a in sub.choices["montecarlo"]._actions)
