"""The showcase trajectory of Section V-A/B and Figures 1-3."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cbfverify.errors import InvalidArgument
from cbfverify.filters import safety_filter
from cbfverify.montecarlo.protocol import Protocol
from cbfverify.montecarlo.rows import saturated_pd
from cbfverify.montecarlo.simulate import Trajectory, _min_h, _norm, trajectory
from cbfverify.output import counted, save_figure, save_npz
from cbfverify.overlays import clipped_circle, overlay_box

if TYPE_CHECKING:  # the several-obstacle module is imported lazily, where a figure is drawn
    from cbfverify.montecarlo.multi import FieldRow

__all__ = ["SHOWCASE", "Showcase", "plot_field", "plot_figures", "showcase"]


#: The showcase trajectory of Section V-A/B (Table I): start, goal, zero initial velocity.
SHOWCASE: dict[str, tuple[float, float]] = {"start": (-4.0, 0.5), "goal": (5.0, 0.0), "velocity": (0.0, 0.0)}


@dataclass(frozen=True, slots=True)
class Showcase:
    """The showcase trajectory of Section V-B under both rows, with the between-sample minimum if available."""

    protocol: Protocol
    nominal: Trajectory
    filtered: Trajectory
    filtered_between_min_h: float | None
    nominal_between_min_h: float | None


def showcase(protocol: Protocol | None = None) -> Showcase:
    """Simulate the showcase trajectory (start [-4, 0.5], goal [5, 0], zero velocity) with both rows."""
    protocol = Protocol() if protocol is None else protocol
    s = SHOWCASE
    nom = trajectory(s["start"], s["velocity"], s["goal"], protocol, saturated_pd)
    fil = trajectory(s["start"], s["velocity"], s["goal"], protocol, safety_filter)
    between: list[float | None] = []
    for tr in (fil, nom):
        try:
            mh = _min_h()
        except InvalidArgument:
            between.append(None)
            continue
        hm, _ = mh(tr.p[:-1], tr.v[:-1], tr.u, protocol.dt, protocol.params)
        between.append(float(min(np.min(hm), tr.h.min())))
    return Showcase(protocol, nom, fil, between[0], between[1])


def plot_figures(sc: Showcase, outdir: str | Path) -> list[Path]:
    """Figures 1-3 of the paper for the showcase, as PNG and SVG (matplotlib Agg), plus the raw arrays (.npz).

    Fig. 1: trajectories with the obstacle; Fig. 2: control norms with U_max; Fig. 3: h(t).
    Every file is written atomically and byte-reproducibly (:func:`cbfverify.output.save_figure`,
    :func:`cbfverify.output.save_npz`): regenerating the tracked ``docs/img`` changes nothing.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    prot, prm = sc.protocol, sc.protocol.params
    par = (f"$k_p$={prot.kp:g}, $k_d$={prot.kd:g}, $\\lambda$={prm.lam:g}, $U_{{max}}$={prm.u_max:g}, "
           f"dt={prot.dt:g} s, {prot.integrator}")
    files: list[Path] = []

    def save(fig: Any, name: str) -> None:
        for ext in ("png", "svg"):
            path = out / f"{name}.{ext}"
            save_figure(fig, path, option="--figures", dpi=150, bbox_inches="tight")
            files.append(path)
        plt.close(fig)

    nom, fil = sc.nominal, sc.filtered
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.add_patch(plt.Circle(prm.obstacle_center, prm.obstacle_radius, color="0.6", alpha=0.6, label="obstacle"))
    ax.plot(nom.p[:, 0], nom.p[:, 1], "r--", label="saturated PD (no CBF)")
    ax.plot(fil.p[:, 0], fil.p[:, 1], "b-", label="saturate + CBF")
    ax.plot(*SHOWCASE["start"], "ko", label="start")
    ax.plot(*SHOWCASE["goal"], "k*", markersize=10, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$ [m]")
    ax.set_ylabel("$p_y$ [m]")
    ax.set_title("Fig. 1: trajectories, start (-4, 0.5), goal (5, 0)\n" + par, fontsize=9)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.42), ncol=5)
    ax.grid(alpha=0.3)
    save(fig, "fig1_trajectories")

    tu = fil.t[:-1]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(tu, _norm(fil.u_nom), "g--", label="nominal PD $\\|u_{nom}\\|$")
    ax.plot(tu, _norm(fil.u_sat), "r:", label="saturated $\\|\\tilde u\\|$")
    ax.plot(tu, _norm(fil.u), "b-", label="filtered $\\|u^*\\|$")
    ax.axhline(prm.u_max, color="k", ls="--", lw=1, label="$U_{max}$")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("control norm [m/s$^2$]")
    ax.set_title("Fig. 2: control input norm along the filtered trajectory\n" + par, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "fig2_control_norms")

    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(nom.t, nom.h, "r--", label="saturated PD (no CBF)")
    ax.plot(fil.t, fil.h, "b-", label="saturate + CBF")
    ax.axhline(0.0, color="k", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("h(t) = $\\|p - p_o\\|^2 - r_o^2$ [m$^2$]")
    ax.set_title("Fig. 3: barrier function h(t)\n" + par, fontsize=9)
    ax.legend(fontsize=8)
    # Inset: the dip through zero is small on the full scale (h ranges over ~90 m^2).
    ins = ax.inset_axes((0.6, 0.47, 0.36, 0.32))
    ins.plot(nom.t, nom.h, "r--")
    ins.plot(fil.t, fil.h, "b-")
    ins.axhline(0.0, color="k", lw=1)
    ins.set_xlim(0.0, 6.0)
    ins.set_ylim(-1.5, 6.0)
    ins.set_xlabel("t [s]", fontsize=7)
    ins.set_ylabel("h [m$^2$]", fontsize=7)
    ins.tick_params(labelsize=7)
    ins.grid(alpha=0.3)
    ax.grid(alpha=0.3)
    save(fig, "fig3_barrier")

    raw = out / "fig1_3_showcase.npz"
    save_npz(raw, {"t": fil.t, "p_nominal": nom.p, "p_filter": fil.p, "h_nominal": nom.h, "h_filter": fil.h,
                   "u_nom": fil.u_nom, "u_sat": fil.u_sat, "u_filter": fil.u}, option="--figures")
    files.append(raw)
    return files


def _field_extent(paths: dict[str, Any], p0: Any, goal: Any, scene: Any) -> tuple[float, float, float, float]:
    """The axes of the field figure: the trajectories, starts and goals, and every obstacle no larger than them.

    An obstacle of a radius more than twice the size of that box (a wall modelled as a huge disk)
    is drawn clipped to it instead of widening it; 5 % margins. ``(xmin, xmax, ymin, ymax)``.
    """
    pts = [np.asarray(p0, dtype=float).reshape(-1, 2), np.asarray(goal, dtype=float).reshape(-1, 2)]
    pts += [np.asarray(ps, dtype=float).reshape(-1, 2) for ps in paths.values()]
    allp = np.concatenate(pts)
    allp = allp[np.isfinite(allp).all(axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    size = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-9))
    for o in scene.obstacles:
        if o.radius <= 2 * size:
            c = np.asarray(o.center, dtype=float)
            lo, hi = np.minimum(lo, c - o.radius), np.maximum(hi, c + o.radius)
    mx, my = 0.05 * max(hi[0] - lo[0], 1e-9), 0.05 * max(hi[1] - lo[1], 1e-9)
    return float(lo[0] - mx), float(hi[0] + mx), float(lo[1] - my), float(hi[1] + my)


def plot_field(exp: Any, outdir: str | Path, *, trajectories: int = 40, rows: Sequence[FieldRow] | None = None
               ) -> list[Path]:
    """Trajectories over the obstacle field, one panel per row (PNG, SVG) and the raw arrays (.npz).

    The first ``trajectories`` trials of every row of ``exp.results`` (the ``sampled-data`` row
    and any custom row included) are re-simulated (the arithmetic of the study) and drawn over
    the obstacles: red where the trial collides, grey where it stalls, blue otherwise; starts
    are dots, goals stars. The .npz holds ``p_<row>`` for every row.

    Parameters
    ----------
    exp
        A :class:`cbfverify.montecarlo.multi.FieldExperiment`.
    outdir
        Folder of ``field_trajectories.{png,svg,npz}`` (created if missing).
    trajectories
        Trials drawn per row (the first ones).
    rows
        The :class:`~cbfverify.montecarlo.multi.FieldRow` objects to re-simulate, looked up by
        name; default ``exp.rows`` (the rows the study ran), or the default rows for an
        experiment assembled without them.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    InvalidArgument
        A row of ``exp.results`` with no row object to re-simulate it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    from cbfverify.montecarlo.multi import _batch_trajectories, default_field_rows

    prot, prm, scene = exp.protocol, exp.protocol.params, exp.scene
    # Every row that was run, in the study's order: the rows come from the experiment itself, not
    # from the default list, which would drop --sampled-data and custom rows without a word.
    given = tuple(rows) if rows is not None else (tuple(exp.rows) or default_field_rows())
    known = {r.name: r for r in given}
    missing = [name for name in exp.results if name not in known]
    if missing:
        raise InvalidArgument(f"plot_field: no row to re-simulate {missing}; pass rows= with them "
                              f"(have {sorted(known)})")
    drawn = [known[name] for name in exp.results]
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    m = min(trajectories, len(exp.trials))
    sub = exp.trials.subset(np.arange(m))
    raw: dict[str, Any] = {"centers": np.array([o.center for o in scene.obstacles]),
                           "radii": np.array([o.radius for o in scene.obstacles]), "p0": sub.p0, "goal": sub.goal}
    paths = {row.name: _batch_trajectories(sub, prot, scene, row) for row in drawn}
    ext = _field_extent(paths, sub.p0, sub.goal, scene)
    # Constrained layout: with equal aspect, a scene taller than wide shrinks the panels, and the
    # figure title would lie over theirs (as in the scene maps). The height follows the extent's
    # aspect (clamped), so that a wide field is not drawn as a strip under a band of white.
    aspect = min(max((ext[3] - ext[2]) / (ext[1] - ext[0]), 0.25), 2.5)
    fig, axes = plt.subplots(1, len(drawn), figsize=(4.2 * len(drawn), 4.2 * aspect + 1.6), squeeze=False,
                             sharex=True, sharey=True, layout="constrained")
    box = overlay_box(ext)
    for ax, row in zip(axes[0], drawn, strict=True):
        res = exp.results[row.name]
        ps = paths[row.name]
        raw[f"p_{row.name}"] = ps
        for o in scene.obstacles:
            # The visible part only (overlays.clipped_circle): a whole disk of radius 1e6 would set
            # the axes to +-1e6 m and hide the trajectories, and cost Agg seconds to fill.
            disk = clipped_circle(o.center, o.radius, box, disk=True)
            if disk is not None:
                ax.add_patch(PathPatch(MplPath(*disk), facecolor="0.6", edgecolor="none", alpha=0.6))
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        for i in range(m):
            col = "r" if res.collided[i] else ("0.45" if res.stalled[i] else "b")
            ax.plot(ps[i, :, 0], ps[i, :, 1], "-", color=col, lw=0.8, alpha=0.8)
        ax.plot(sub.p0[:, 0], sub.p0[:, 1], "k.", ms=3)
        ax.plot(sub.goal[:, 0], sub.goal[:, 1], "k*", ms=4)
        s = res.summary()
        ax.set_title(f"{row.name}: {100 * s['collisions']['rate']:.1f}% collide, "
                     f"{100 * s['stalls']['rate']:.1f}% stall\n(all {len(res):,} trials)", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("$p_x$ [m]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("$p_y$ [m]")
    fig.suptitle(f"{counted(len(scene), 'obstacle')}, first {counted(m, 'trial')} "
                 "(red: collision, grey: stall, blue: reached); "
                 f"$k_p$={prot.kp:g}, $k_d$={prot.kd:g}, $\\lambda$={prm.lam:g}, $U_{{max}}$={prm.u_max:g}, "
                 f"dt={prot.dt:g} s, {prot.integrator}", fontsize=9)
    files: list[Path] = []
    for fmt in ("png", "svg"):
        path = out / f"field_trajectories.{fmt}"
        save_figure(fig, path, option="--figures", dpi=150, bbox_inches="tight")
        files.append(path)
    plt.close(fig)
    files.append(save_npz(out / "field_trajectories.npz", raw, option="--figures"))
    return files
