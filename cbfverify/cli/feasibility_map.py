"""``cbfverify feasibility-map``: maps of where the filter's guarantees hold, over a slice of the state space."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

from cbfverify import maps
from cbfverify.cli._common import (
    ExitStatus,
    add_params_options,
    changed_options,
    finite_float,
    params_from,
    path_text,
    remember_defaults,
    whole_number,
)
from cbfverify.errors import InvalidArgument
from cbfverify.output import check_distinct_files, check_output_dir, check_output_path, counted, staged_dir
from cbfverify.progress import Progress

#: Above this estimated size of the .npz (before compression) the command warns first (~100 MB).
NPZ_WARN_BYTES = 100 * 1024 * 1024

#: Options a --scene map has no use for, with why: (argparse dest, flag, reason). The scene map is a
#: position slice over the scene file's obstacles with the layers of cbfverify.field_maps, so the
#: other slices' fixed values, the single obstacle and the intersample layer's period mean nothing.
_NOT_WITH_SCENE: tuple[tuple[str, str, str], ...] = (
    ("tangential_speed", "--tangential-speed", "a radial-slice option"),
    ("direction", "--direction", "a radial-slice option"),
    ("position", "--position", "a heading-slice option"),
    ("dt", "--dt", "the period of the single-obstacle intersample_dip layer, which a scene map does not have"),
    ("obstacle_center", "--obstacle-center", "the single obstacle's; the scene file gives the obstacles"),
    ("obstacle_radius", "--obstacle-radius", "the single obstacle's; the scene file gives the obstacles"),
)

#: The slice-specific options of the single-obstacle map, with the slice each belongs to (argparse dest,
#: flag, slice); maps.MapSpec uses each field for its slice only. --velocity (default None, so that an
#: explicit --velocity 1 0 is refused too) is checked on its own in run().
_SLICE_OPTIONS: tuple[tuple[str, str, str], ...] = (
    ("tangential_speed", "--tangential-speed", "radial"),
    ("direction", "--direction", "radial"),
    ("position", "--position", "heading"),
)


#: Bytes of arrays per node of a map: :data:`cbfverify.maps.MAX_NODES` (25 million) take about 3 GB.
_NODE_BYTES = 120
#: The most nodes per axis: the square grid's nodes at most :data:`cbfverify.maps.MAX_NODES`.
MAX_RESOLUTION = math.isqrt(maps.MAX_NODES)
#: :data:`cbfverify.field_maps.FIELD_MAX_COST`, for --help (not imported here: the several-obstacle
#: machinery costs every command its import; tests/test_maps.py checks the two agree).
FIELD_MAX_COST = 64_000_000


def _resolution(text: str) -> int:
    """Nodes per axis for argparse: a whole number >= 2 (a grid needs two nodes a side), one message below it."""
    return whole_number(text, 2, " (a grid needs two nodes a side)")


def _check_resolution(n: int) -> None:
    """Refuse a position, radial or heading map above :data:`MAX_RESOLUTION`, with the memory it would take.

    ``maps.MapSpec`` refuses it too, without saying why; a --scene map has its own, smaller bound
    (``field_maps.check_field_size``, which says it).
    """
    if n > MAX_RESOLUTION:
        raise InvalidArgument(f"--resolution {n:,}: {n:,} x {n:,} nodes is above maps.MAX_NODES = {maps.MAX_NODES:,} "
                              f"({MAX_RESOLUTION:,} a side): its arrays would take about "
                              f"{n * n * _NODE_BYTES / 1e9:.3g} GB of memory")


def _stem(text: str) -> str:
    """``--name`` for argparse: a plain file name without its suffix, written into ``--out`` and nowhere else.

    A separator or ``..`` would put the files outside ``--out`` (``--name ../escaped``), and so would
    ``.`` (``DIR/.`` is ``DIR``: ``DIR.png`` beside it); ``''`` was silently taken for the default
    name; no file name can hold a NUL byte.
    """
    seps = {"/", os.sep, *((os.altsep,) if os.altsep else ())}
    if not text or text in (".", "..") or any(c in text for c in seps) or "\0" in text:
        raise argparse.ArgumentTypeError(f"{text!r} is not a plain file name: give a stem such as map_position, "
                                         "without a folder (the files go into --out)")
    return text


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "feasibility-map",
        help="draw where the filter's guarantees hold over a 2-D slice of the state space",
        description="Evaluate the layers " + ", ".join(maps.LAYERS) + " on a grid over a slice of the state "
        "space and write DIR/map_<slice>.png, .svg and a compressed .npz (axes x, y, the states velocity and "
        "position where not the grid itself, and one array per layer, layer[i, j] at (x[j], y[i]); "
        "cbfverify.maps.load_npz reads it back with the full states). "
        "Slices: 'position' (x, y = p [m] at the fixed --velocity), 'radial' "
        "(x = distance to the obstacle centre [m], y = approach speed [m/s], at --tangential-speed along the ray "
        "--direction), 'heading' (x = speed [m/s], y = heading [deg] from the direction to the obstacle centre, "
        "at --position). See docs/feasibility_maps.md. Exit status 0 on success, 2 on bad usage or an unusable "
        "--out (checked before the run), 130 when interrupted.",
    )
    p.add_argument("--slice", choices=maps.SLICES, default="position", help="the slice (default position)")
    p.add_argument("--velocity", type=finite_float, nargs=2, metavar=("VX", "VY"), default=None,
                   help="fixed velocity [m/s] of the position slice (default 1 0)")
    p.add_argument("--extent", type=finite_float, nargs=4, metavar=("XMIN", "XMAX", "YMIN", "YMAX"), default=None,
                   help="grid extent in the slice's units (defaults: position -4 4 -3 3, radial 0 4 -2 4, "
                   "heading 0 4 -180 180)")
    p.add_argument("--resolution", type=_resolution, default=300, metavar="N",
                   help=f"grid nodes per axis, 2 to {MAX_RESOLUTION:,} (default 300; with --scene N x N x (K + 6) "
                   f"at most {FIELD_MAX_COST:,} for K obstacles, about 4 GB)")
    p.add_argument("--out", metavar="DIR", type=path_text, required=True, help="output directory (created if missing)")
    p.add_argument("--dt", type=finite_float, default=0.01, help="sample period of intersample_dip [s] (default 0.01)")
    p.add_argument("--goal", type=finite_float, nargs=2, metavar=("GX", "GY"), default=[5.0, 0.0],
                   help="goal of the PD nominal (default 5 0)")
    p.add_argument("--kp", type=finite_float, default=1.0, help="PD gain k_p (default 1.0)")
    p.add_argument("--kd", type=finite_float, default=0.5, help="PD gain k_d (default 0.5)")
    p.add_argument("--tangential-speed", type=finite_float, default=0.0, metavar="VT",
                   help="radial slice: fixed tangential speed [m/s], counter-clockwise positive (default 0)")
    p.add_argument("--direction", type=finite_float, default=180.0, metavar="DEG",
                   help="radial slice: angle of the ray from the obstacle centre [deg] (default 180)")
    p.add_argument("--position", type=finite_float, nargs=2, metavar=("PX", "PY"), default=[-2.0, 0.5],
                   help="heading slice: fixed position [m] (default -2 0.5)")
    p.add_argument("--name", type=_stem, default=None,
                   help="file stem, a plain file name without a folder (default map_<slice>)")
    p.add_argument("--no-svg", action="store_true", help="write no SVG")
    p.add_argument("--no-npz", action="store_true", help="write no .npz (the figures only)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr (shown in a terminal)")
    add_params_options(p)
    # Several obstacles (issue 18): cbfverify.field_maps.
    p.add_argument("--scene", metavar="FILE.json", type=path_text, default=None,
                   help="map a several-obstacle scene ({\"obstacles\": [{\"center\": [x, y], \"radius\": r}, "
                   "...]}) over positions at the fixed --velocity: layers joint_infeasible (17), "
                   "halfplane_infeasible, squeeze (joint infeasible although each obstacle alone passes (18)), "
                   "naive_violates (the sequential composition violates a constraint), norm_bound_active; writes "
                   "DIR/map_scene.png, .svg, .npz (--extent defaults to the scene's box plus 1.5 m); "
                   + ", ".join(flag for _, flag, _ in _NOT_WITH_SCENE) + " do not apply")
    p.set_defaults(func=run)
    remember_defaults(p, tuple(dict.fromkeys(dest for dest, _, _ in (*_NOT_WITH_SCENE, *_SLICE_OPTIONS))))


def run(args: argparse.Namespace) -> int:
    if args.scene is not None:
        return _run_scene(args)
    if args.velocity is not None and args.slice != "position":
        raise InvalidArgument(f"--velocity applies to the position slice only, not to --slice {args.slice}")
    # The other slices' fixed values were ignored without a word (--direction 10 on the position
    # slice drew the default map); a value equal to the default is harmless and accepted.
    changed = changed_options(args, tuple(dest for dest, _, _ in _SLICE_OPTIONS))
    wrong = []
    for dest, flag, owner in _SLICE_OPTIONS:
        if dest in changed and args.slice != owner:
            value = getattr(args, dest)
            shown = " ".join(f"{x:g}" for x in value) if isinstance(value, (list, tuple)) else f"{value:g}"
            wrong.append(f"{flag} {shown} applies to the {owner} slice only")
    if wrong:  # every one at once, as the --scene refusal names them
        raise InvalidArgument("; ".join(wrong) + f", not to --slice {args.slice}")
    _check_resolution(args.resolution)
    spec = maps.MapSpec(
        slice=args.slice,
        extent=None if args.extent is None else tuple(args.extent),
        resolution=args.resolution,
        velocity=(1.0, 0.0) if args.velocity is None else tuple(args.velocity),
        tangential_speed=args.tangential_speed,
        direction_deg=args.direction,
        position=tuple(args.position),
        goal=tuple(args.goal),
        kp=args.kp,
        kd=args.kd,
        dt=args.dt,
        params=params_from(args),
    )
    # args.out as given, not Path(args.out): Path('') is '.', and '' must be refused as sweep --out '' is.
    out = check_output_dir(args.out, "--out")
    stem = out / (args.name or f"map_{spec.slice}")
    formats = ("png",) if args.no_svg else ("png", "svg")
    for fmt in (*formats, *(() if args.no_npz else ("npz",))):
        check_output_path(stem.with_name(f"{stem.name}.{fmt}"), "--out", stdout=False)
    if not args.no_npz:
        size = maps.npz_size_estimate(spec)
        if size > NPZ_WARN_BYTES:
            print(f"cbfverify feasibility-map: warning: the .npz will hold about {size / 1e6:,.0f} MB of arrays "
                  "before compression (the file is smaller, by how much depends on the map); --no-npz skips it",
                  file=sys.stderr)
    fmap = maps.compute_map(spec, progress=Progress(enabled=False if args.no_progress else None))
    t0 = time.perf_counter()
    # The figures and the arrays replace the previous ones together (staged_dir), or not at all:
    # an interrupt while rendering replaced the PNG and left the older SVG and .npz (a review).
    with staged_dir(out, _owned(stem), option="--out") as stage:
        written = maps.render_map(fmap, stage / stem.name, formats=formats)
        if not args.no_npz:
            written.append(fmap.save_npz(stage / f"{stem.name}.npz"))
    written = [out / w.name for w in written]
    render_s = time.perf_counter() - t0
    nx, ny = spec.resolution  # type: ignore[misc]
    print(f"{spec.slice} slice, {nx} x {ny} grid: layers in {fmap.seconds:.2f} s, figures in {render_s:.2f} s")
    for name in ("feasible", "norm_violation_pd", "norm_violation_worst", "second_order_set"):
        frac = float(fmap.layers[name].mean())
        print(f"  {name:22s} {100.0 * frac:6.2f}% of nodes")
    for path in written:
        print(f"wrote {path}", file=sys.stderr)
    return ExitStatus.OK


def _owned(stem: Path) -> tuple[str, ...]:
    """The file names a map of ``stem`` owns in ``--out``, replaced together.

    A stale one (an SVG of an earlier run, now with ``--no-svg``) is removed, so that the folder
    never mixes two maps.
    """
    return tuple(f"{stem.name}.{ext}" for ext in ("png", "svg", "npz"))


def _reject_options_without_scene_meaning(args: argparse.Namespace) -> None:
    """Raise :class:`InvalidArgument` if an option of :data:`_NOT_WITH_SCENE` differs from its default.

    A --scene map would otherwise run and silently ignore it (a user asking for a radial
    tangential speed or an obstacle centre gets a map that does not show it).
    """
    changed = changed_options(args, tuple(dest for dest, _, _ in _NOT_WITH_SCENE))
    given = [(flag, why) for dest, flag, why in _NOT_WITH_SCENE if dest in changed]
    if given:
        raise InvalidArgument("--scene maps positions over the scene's obstacles and does not use "
                              + "; ".join(f"{flag} ({why})" for flag, why in given) + ": drop "
                              + ("it" if len(given) == 1 else "them"))


def _run_scene(args: argparse.Namespace) -> int:
    from cbfverify import field_maps
    from cbfverify.scene import load_scene

    if args.slice != "position":
        raise InvalidArgument(f"--scene maps the position slice only, not --slice {args.slice}")
    _reject_options_without_scene_meaning(args)
    scene = load_scene(args.scene)
    spec = field_maps.FieldMapSpec(
        extent=None if args.extent is None else tuple(args.extent), resolution=args.resolution,
        velocity=(1.0, 0.0) if args.velocity is None else tuple(args.velocity), goal=tuple(args.goal), kp=args.kp,
        kd=args.kd, params=params_from(args))
    # The default extent depends on the scene: its float64 grid check (a given extent's ran in
    # FieldMapSpec) before the output directory is made or any layer computed.
    spec.extent_for(scene)
    field_maps.check_field_size(spec, scene)
    out = check_output_dir(args.out, "--out")  # as given: see run()
    stem = out / (args.name or "map_scene")
    formats = ("png",) if args.no_svg else ("png", "svg")
    files = [stem.with_name(f"{stem.name}.{fmt}") for fmt in (*formats, *(() if args.no_npz else ("npz",)))]
    for path in files:
        check_output_path(path, "--out", stdout=False)
    # The scene file could be one of them (--out beside it, --name its stem): it would be overwritten.
    check_distinct_files({f"--out ({f.name})": f for f in files}, {"--scene": Path(args.scene)})
    fmap = field_maps.compute_field_map(scene, spec)
    with staged_dir(out, _owned(stem), option="--out") as stage:  # together or not at all, as run()'s
        written = field_maps.render_field_map(fmap, stage / stem.name, formats=formats, npz=not args.no_npz)
    written = [out / w.name for w in written]
    counts = fmap.counts()
    print(f"scene {args.scene}: {counted(len(scene), 'obstacle')}, {args.resolution} x {args.resolution} grid, "
          f"{counts['outside']:,} nodes outside the obstacles, layers in {fmap.seconds:.2f} s")
    for name in field_maps.FIELD_LAYERS:
        frac = counts[name] / max(1, counts["outside"])
        print(f"  {name:22s} {100.0 * frac:6.2f}% of the nodes outside the obstacles ({counts[name]:,})")
    for path in written:
        print(f"wrote {path}", file=sys.stderr)
    return ExitStatus.OK
