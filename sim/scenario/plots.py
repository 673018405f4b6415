"""PNG figures like the paper's: top view (Fig. 5/9/12), x(t) and y(t) with the planner reference
(Fig. 6/8/10), distances to the target and between vehicles (Fig. 13).

Matplotlib with the Agg backend (no display), on ``flightd sim``'s main thread after the run.
Inputs are :class:`~sim.scenario.metrics.Trajectories` plus optional planner references
``{vehicle_id: (t_s (K,), p_ref_m (K, 3))}``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from sim.scenario.metrics import Trajectories, target_distances_m

References = Mapping[int, tuple[np.ndarray, np.ndarray]]


def _front_xy(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)], axis=1)


def plot_top_view(traj: Trajectories, path: str, *, arrows: int = 14, title: str = "") -> str:
    """Trajectories seen from above with heading arrows (body x) at regular times."""
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=110)
    ax.plot(traj.target_m[:, 0], traj.target_m[:, 1], "k-", lw=2, label="target (UGV)")
    ax.plot(traj.target_m[-1, 0], traj.target_m[-1, 1], "ks", ms=7)
    idx = np.linspace(0, len(traj.t_s) - 1, arrows).astype(int)
    for k, vid in enumerate(traj.vehicle_ids):
        p = traj.positions_m[vid]
        (line,) = ax.plot(p[:, 0], p[:, 1], lw=1.2, label=f"uav{vid}")
        f = _front_xy(traj.attitudes[vid][idx])
        ax.quiver(
            p[idx, 0],
            p[idx, 1],
            f[:, 0],
            f[:, 1],
            color=line.get_color(),
            angles="xy",
            scale_units="xy",
            scale=2.5,
            width=0.004,
            zorder=3 + k,
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title(title or "Top view (arrows: front axis)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_xy_time(traj: Trajectories, path: str, references: References | None = None, title: str = "") -> str:
    """x(t) and y(t) of every vehicle (solid) with its planner reference (dotted) and the target."""
    fig, axes = plt.subplots(2, 1, figsize=(8.0, 5.6), dpi=110, sharex=True)
    for axis, ax in enumerate(axes):
        ax.plot(traj.t_s, traj.target_m[:, axis], "k-", lw=1.5, label="target")
        for vid in traj.vehicle_ids:
            (line,) = ax.plot(traj.t_s, traj.positions_m[vid][:, axis], lw=1.2, label=f"uav{vid}")
            if references and vid in references:
                tr, pr = references[vid]
                ax.plot(tr, pr[:, axis], ":", color=line.get_color(), lw=1.2, label=f"uav{vid} ref")
        ax.set_ylabel(("x east", "y north")[axis] + " [m]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=2)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(title or "Position vs time (dotted: PSO reference)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_distances(
    traj: Trajectories, path: str, *, target_distance_m: float, safety_distance_m: float, title: str = ""
) -> str:
    """Distance of each vehicle to the target and between each pair, against desired values."""
    ids = traj.vehicle_ids
    n = len(ids)
    fig, axes = plt.subplots(2, 1, figsize=(8.0, 5.6), dpi=110, sharex=True)
    d = target_distances_m(traj)
    for k, vid in enumerate(ids):
        axes[0].plot(traj.t_s, d[k], lw=1.2, label=f"uav{vid}–target")
    axes[0].axhline(target_distance_m, color="k", ls="--", lw=1, label=f"desired {target_distance_m:g} m")
    axes[0].set_ylabel("to target [m]")
    desired = (
        sorted({2 * target_distance_m * math.sin(math.pi * k / n) for k in range(1, n // 2 + 1)})
        if n > 1
        else []
    )
    for a in range(n):
        for c in range(a + 1, n):
            dd = np.linalg.norm(traj.positions_m[ids[a]] - traj.positions_m[ids[c]], axis=1)
            axes[1].plot(traj.t_s, dd, lw=1.2, label=f"uav{ids[a]}–uav{ids[c]}")
    for v in desired:
        axes[1].axhline(v, color="k", ls="--", lw=1)
    axes[1].axhline(safety_distance_m, color="r", ls="-", lw=1, label=f"safety c = {safety_distance_m:g} m")
    axes[1].set_ylabel("between vehicles [m]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    axes[0].set_title(title or "Distances (dashed: desired)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_all(
    traj: Trajectories,
    out_dir: str,
    *,
    target_distance_m: float,
    safety_distance_m: float,
    references: References | None = None,
    name: str = "",
) -> list[str]:
    """The three figures into ``out_dir``; returns their paths."""
    os.makedirs(out_dir, exist_ok=True)
    return [
        plot_top_view(traj, os.path.join(out_dir, "top_view.png"), title=f"{name}: top view" if name else ""),
        plot_xy_time(
            traj,
            os.path.join(out_dir, "xy_time.png"),
            references,
            title=f"{name}: x(t), y(t) (dotted: PSO reference)" if name else "",
        ),
        plot_distances(
            traj,
            os.path.join(out_dir, "distances.png"),
            target_distance_m=target_distance_m,
            safety_distance_m=safety_distance_m,
            title=f"{name}: distances" if name else "",
        ),
    ]
