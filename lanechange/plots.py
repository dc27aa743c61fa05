"""PNG plots of the comparison report (matplotlib, Agg backend; no display needed).

closed_loop_bars(doc, path)        one panel per closed-loop metric: a bar per agent, 95% interval
family_bars(doc, path)             per scenario family: collision rate and progress per agent
paired_plot(rows, columns, ...)    per metric: each row's paired difference from the reference row with
                                   its 95% interval, and a zero line
plan_figure(scene, plans, path)    the paper's Fig. 3: planned trajectories over the lanes (ego frame,
                                   x forward, y left), and the planned controls over the horizon
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lanechange.dynamics import DT  # noqa: E402
from lanechange.metrics import aggregate  # noqa: E402

CLOSED_LOOP_PANELS = [
    ("collision_rate", "collision rate"),
    ("safety_index", "safety index (s)"),
    ("progress_m", "progress (m)"),
    ("speed_mps", "speed (m/s)"),
    ("acc_mps2", "|acc| (m/s²)"),
    ("lat_acc_mps2", "|lat acc| (m/s²)"),
    ("completion_rate", "completion rate"),
    ("speeding_rate", "speeding rate"),
]
FAMILY_PANELS = [("collision_rate", "collision rate"), ("progress_m", "progress (m)")]
PLAN_COLOURS = {"difflane": "tab:green", "dipp": "tab:orange"}
PLAN_STYLES = {"dipp": "--"}


def _rate_limits(ax, key: str) -> None:
    """Rates on [0, 1]; the other (non-negative) metrics from 0."""
    if key.endswith("_rate"):
        ax.set_ylim(0.0, 1.05)
    else:
        ax.set_ylim(bottom=0.0)


def _bars(ax, names: list[str], stats: list[dict | None], colour=None, offset: float = 0.0, width: float = 0.8, label=None) -> None:
    x = np.arange(len(names)) + offset
    mean = np.array([s["mean"] if s else np.nan for s in stats], dtype=float)
    lo = np.array([s["ci95"][0] if s else np.nan for s in stats], dtype=float)
    hi = np.array([s["ci95"][1] if s else np.nan for s in stats], dtype=float)
    err = np.vstack([np.clip(mean - lo, 0, None), np.clip(hi - mean, 0, None)])
    ax.bar(x, np.nan_to_num(mean), width, yerr=np.nan_to_num(err), capsize=3, color=colour, label=label, edgecolor="black", linewidth=0.5)


def closed_loop_bars(doc: dict[str, Any], path: str | Path) -> Path:
    """Bar charts with 95% bootstrap intervals of the closed-loop metrics in a results.json document."""
    names = list(doc["results"])
    panels = [(k, t) for k, t in CLOSED_LOOP_PANELS if any(k in doc["results"][n]["aggregate"] for n in names)]
    cols = 4
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows + 0.6 + 0.12 * max(len(n) for n in names)), squeeze=False)
    for ax, (key, title) in zip(axes.flat, panels, strict=False):
        _bars(ax, names, [doc["results"][n]["aggregate"].get(key) for n in names], colour="tab:blue")
        ax.set_title(title, fontsize=10)
        _rate_limits(ax, key)
        ax.set_xticks(np.arange(len(names)), names, rotation=60, ha="right", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    fig.suptitle(f"Closed loop on {doc['scenario']}: {doc['episodes']} episodes from seed {doc['seed']} (bars: mean, whiskers: 95% CI)")
    fig.tight_layout()
    return _save(fig, path)


def family_aggregates(doc: dict[str, Any]) -> dict[str, dict[str, dict]]:
    """family -> agent -> aggregate of that agent's episodes of that family."""
    families = sorted({ep["family"] for r in doc["results"].values() for ep in r["episodes"] if "family" in ep})
    return {
        fam: {name: aggregate([ep for ep in r["episodes"] if ep.get("family") == fam]) for name, r in doc["results"].items()}
        for fam in families
    }


def family_bars(doc: dict[str, Any], path: str | Path) -> Path:
    """Per scenario family (episodes carry "family"): collision rate and progress, a bar per agent."""
    fams = family_aggregates(doc)
    names = list(doc["results"])
    families = list(fams) or ["(no episodes)"]
    fig, axes = plt.subplots(len(FAMILY_PANELS), 1, figsize=(max(6, 1.3 * len(families) * max(1, len(names)) / 3 + 3), 7), squeeze=False)
    width = 0.8 / max(1, len(names))
    cmap = plt.get_cmap("tab20")
    for ax, (key, title) in zip(axes[:, 0], FAMILY_PANELS, strict=True):
        for i, name in enumerate(names):
            stats = [fams.get(f, {}).get(name, {}).get(key) for f in families]
            _bars(ax, families, stats, colour=cmap(i % 20), offset=(i - (len(names) - 1) / 2) * width, width=width, label=name)
        ax.set_xticks(np.arange(len(families)), families)
        ax.set_title(f"{title} per scenario family (95% CI)", fontsize=10)
        _rate_limits(ax, key)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=min(4, max(1, len(names))))
    fig.tight_layout()
    return _save(fig, path)


def paired_plot(
    rows: dict[str, dict[str, Any]], columns: list[tuple[str, str, int]], reference: str, path: str | Path, title: str = ""
) -> Path:
    """One panel per column (key, title, better): each row's paired difference from ``reference`` as a
    point with its 95% interval as error bars (red where the interval excludes 0), and a zero line.
    ``rows``: lanechange.report.paired_rows's result."""
    names = list(rows)
    cols = min(4, max(1, len(columns)))
    nrows = -(-len(columns) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, (0.28 * max(1, len(names)) + 1.4) * nrows + 0.6), squeeze=False)
    y = np.arange(len(names))
    for ax, (key, head, better) in zip(axes.flat, columns, strict=False):
        results = [rows[n]["metrics"].get(key) for n in names]
        diff = np.array([r["diff"] if r else np.nan for r in results], dtype=float)
        lo = np.array([r["ci95"][0] if r and r["ci95"] else np.nan for r in results], dtype=float)
        hi = np.array([r["ci95"][1] if r and r["ci95"] else np.nan for r in results], dtype=float)
        real = np.array([bool(r and r["real"]) for r in results])
        err = np.nan_to_num(np.vstack([np.clip(diff - lo, 0, None), np.clip(hi - diff, 0, None)]))
        for mask, colour in ((~real, "tab:grey"), (real, "tab:red")):
            if mask.any():
                ax.errorbar(diff[mask], y[mask], xerr=err[:, mask], fmt="o", color=colour, capsize=3, markersize=4)
        ax.axvline(0.0, color="black", linewidth=0.8)
        ax.set_yticks(y, names, fontsize=7)
        ax.invert_yaxis()
        ax.set_title(f"{head} ({'lower' if better < 0 else 'higher'} is better)", fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    for ax in list(axes.flat)[len(columns) :]:
        ax.set_visible(False)
    fig.suptitle(title or f"Paired differences from {reference} (row - {reference}; 95% interval; red: excludes 0)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plan_figure(scene, plans: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, title: str = "") -> Path:
    """The paper's Fig. 3 on one Scene (batch of 1): each agent's planned trajectory over the lanes
    (centrelines from ``scene.lanes``, available slots only; neighbours at their current positions),
    and below it the planned acceleration and steering over the horizon.

    ``plans``: agent -> (trajectory (T, >=2) in the ego frame, controls (T, 2) = (a m/s², delta rad)).
    """
    fig = plt.figure(figsize=(11, 8))
    grid = fig.add_gridspec(3, 1, height_ratios=[1.6, 1, 1])
    ax = fig.add_subplot(grid[0])
    lanes = scene.lanes[0].numpy()
    mask = scene.lane_mask[0].numpy()
    width = scene.lane_width[0].numpy()
    xmax = max(float(np.nanmax(np.asarray(t)[:, 0])) for t, _ in plans.values()) + 10 if plans else 100.0
    xmin = -20.0
    for k, slot in enumerate(["left", "current", "right"]):
        if not mask[k]:
            continue
        pts = lanes[k][:, :2]
        keep = (pts[:, 0] >= xmin) & (pts[:, 0] <= xmax)
        pts = pts[keep] if keep.sum() >= 2 else pts
        ax.plot(pts[:, 0], pts[:, 1], "--", color="grey", linewidth=1, label="lane centrelines" if k == int(np.argmax(mask)) else None)
        for side in (-1, 1):
            ax.plot(pts[:, 0], pts[:, 1] + side * width[k] / 2, "-", color="black", linewidth=0.6, alpha=0.5)
        limit = float(scene.lane_speed_limit[0, k])
        ax.text(xmin + 1, pts[0, 1] + 0.3, f"{slot}: {limit:.0f} m/s", fontsize=7, color="dimgrey")
    ego_len, ego_wid = scene.ego_size[0].tolist()[:2]
    ax.add_patch(plt.Rectangle((-ego_len / 2, -ego_wid / 2), ego_len, ego_wid, color="tab:red", alpha=0.8, label="ego"))
    nb = scene.neighbor_history[0, :, -1].numpy()
    nb_mask = scene.neighbor_mask[0].numpy()
    sizes = scene.neighbor_size[0].numpy()
    for i in np.flatnonzero(nb_mask):
        x, y = nb[i, 0], nb[i, 1]
        if xmin <= x <= xmax:
            ax.add_patch(
                plt.Rectangle(
                    (x - sizes[i, 0] / 2, y - sizes[i, 1] / 2),
                    sizes[i, 0],
                    sizes[i, 1],
                    color="tab:blue",
                    alpha=0.5,
                    label="neighbours (now)" if i == np.flatnonzero(nb_mask)[0] else None,
                )
            )
    if bool(scene.stop_line_mask[0]):
        sx = float(scene.stop_line[0, 0])
        if xmin <= sx <= xmax:
            red = bool(scene.signal_red[0])
            colour, label = "tab:red" if red else "tab:green", f"stop line ({'red' if red else 'not red'})"
            if bool(scene.lane_only_stop_line[0]):  # the end of the current lane: across that lane only
                sy, half = float(scene.stop_line[0, 1]), float(width[1]) / 2
                ax.plot([sx, sx], [sy - half, sy + half], color=colour, linewidth=3, label=label + ", its lane only")
            else:
                ax.axvline(sx, color=colour, linewidth=3, label=label)
    cmap = plt.get_cmap("tab10")
    for j, (name, (traj, _)) in enumerate(plans.items()):
        traj = np.asarray(traj)
        style = PLAN_STYLES.get(name, "-")
        ax.plot(
            traj[:, 0],
            traj[:, 1],
            style,
            marker="o",
            markersize=2,
            linewidth=2,
            color=PLAN_COLOURS.get(name, cmap(j + 2)),
            label=f"{name} plan",
        )
    ax.set_xlim(xmin, xmax)
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(title or "Planned trajectories (ego frame)", fontsize=10)
    ax_a = fig.add_subplot(grid[1])
    ax_d = fig.add_subplot(grid[2], sharex=ax_a)
    for j, (name, (_, controls)) in enumerate(plans.items()):
        controls = np.asarray(controls)
        t = DT * np.arange(1, len(controls) + 1)
        colour = PLAN_COLOURS.get(name, cmap(j + 2))
        style = PLAN_STYLES.get(name, "-")
        ax_a.plot(t, controls[:, 0], style, color=colour, label=name)
        ax_d.plot(t, controls[:, 1], style, color=colour, label=name)
    ax_a.set_ylabel("acceleration (m/s²)")
    ax_d.set_ylabel("steering (rad)")
    ax_d.set_xlabel("time over the horizon (s)")
    for a in (ax_a, ax_d):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
