"""Pictures of a plan: joint angle, velocity and acceleration over time (as the paper's Fig. 14), the TCP
speed, and for a swarm the convergence of its variants (as Fig. 11)."""

from __future__ import annotations

import numpy as np

from app.files import save_figure
from app.kinematics.fk import tool_velocity_batch
from app.kinematics.model import ArmModel
from app.planning.trajectory import JointTrajectory


def save(path: str, traj: JointTrajectory, model: ArmModel,
         histories: dict[str, np.ndarray] | None = None, rate: float = 200.0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, q, qd, qdd = traj.grid(rate)
    tcp = np.linalg.norm(tool_velocity_batch(model, q, qd), axis=1)
    rows = 5 if histories else 4
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.3 * rows), constrained_layout=True)
    for ax, data, label, limit in ((axes[0], np.degrees(q), "angle (°)", None),
                                   (axes[1], qd, "velocity (rad/s)", model.max_velocity),
                                   (axes[2], qdd, "acceleration (rad/s²)", model.max_acceleration)):
        for j in range(6):
            line, = ax.plot(t, data[:, j], label=f"J{j + 1}")
            if limit is not None:
                ax.axhline(limit[j], color=line.get_color(), lw=0.5, ls=":")
                ax.axhline(-limit[j], color=line.get_color(), lw=0.5, ls=":")
        ax.set_ylabel(label)
        for s in traj.starts[1:-1]:
            ax.axvline(s, color="grey", lw=0.5, ls="--")
    axes[0].legend(ncol=6, fontsize="small", loc="upper center")
    axes[0].set_title(f"{traj.duration:.3f} s, segments " + ", ".join(f"{x:.3f}" for x in traj.segment_times))
    axes[3].plot(t, tcp, color="k")
    axes[3].axhline(model.max_tcp_speed, color="r", lw=0.8, ls=":")
    axes[3].set_ylabel("TCP speed (m/s)")
    axes[3].set_xlabel("time (s)")
    if histories:
        ax = axes[4]
        for name, h in histories.items():
            ax.plot(np.arange(1, len(h) + 1), h, label=name)
        ax.set_xlabel("iteration")
        ax.set_ylabel("best duration (s)")
        ax.set_yscale("log")
        ax.legend()
    save_figure(path, fig)
    plt.close(fig)
