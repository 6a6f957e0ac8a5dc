"""PNG figures of a recorded run: the path, the drive torques (paper Fig. 8), the I-channels with and
without their unproductive part (Fig. 3) and the tracking error."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from firmware_model.mechanism import Mechanism, WorkspaceError
from firmware_model.projection import project

from ..runners.recorder import running_rows


def productive_i_channels(arrays: dict[str, np.ndarray], mechanism: Mechanism) -> np.ndarray:
    """The productive part (eq. 11) of the recorded S-channels at the recorded `x_est` (for the PSD laws
    the measured tool point: where the law itself projected)."""
    out = np.zeros_like(arrays["i_channel"])
    for k, (x, s) in enumerate(zip(arrays["x_est"], arrays["i_channel"], strict=True)):
        try:
            out[k] = project(mechanism.r1(mechanism.inverse(float(x[0]), float(x[1]))), list(s))
        except WorkspaceError:
            out[k] = np.nan
    return out


def write_run_plots(
    arrays: dict[str, np.ndarray], meta: dict[str, Any], mechanism: Mechanism, out_dir: str | Path
) -> list[Path]:
    """Write the four figures into out_dir; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = running_rows(arrays)
    t = arrays["t"][run]
    label = f"{meta.get('law', '')} ({meta.get('arithmetic', '')})"
    files = []

    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(arrays["x_des"][run, 0] * 1e3, arrays["x_des"][run, 1] * 1e3, "k--", lw=1, label="desired")
    ax.plot(arrays["x_true"][run, 0] * 1e3, arrays["x_true"][run, 1] * 1e3, lw=1, label="actual (true)")
    ax.set(xlabel="x [mm]", ylabel="y [mm]", title=f"tool path - {label}", aspect="equal")
    ax.legend()
    files.append(save_figure(fig, out / "path.png"))

    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for i, a in enumerate(axes):
        a.plot(t, arrays["torque_cmd"][run, i], lw=0.8)
        a.set_ylabel(f"u{i + 1} [N·m]")
    axes[0].set_title(f"drive torques (arm side) - {label}  (paper Fig. 8)")
    axes[-1].set_xlabel("t [s]")
    files.append(save_figure(fig, out / "torques.png"))

    prod = productive_i_channels({k: v[run] for k, v in arrays.items()}, mechanism)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i in range(4):
        axes[0].plot(t, arrays["i_channel"][run, i], lw=0.8, label=f"drive {i + 1}")
        axes[1].plot(t, prod[:, i], lw=0.8, label=f"drive {i + 1}")
    axes[0].set(ylabel="S-channel [N·m]", title=f"I/S-channels - {label}  (paper Fig. 3)")
    axes[1].set(ylabel="productive part [N·m]", xlabel="t [s]")
    axes[0].plot(t, arrays["i_unproductive"][run], "k", lw=1.2, label="unproductive norm")
    axes[0].legend(fontsize=7, ncol=5)
    files.append(save_figure(fig, out / "i_channels.png"))

    err = np.linalg.norm(arrays["x_true"][run] - arrays["x_des"][run], axis=1)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.semilogy(t, np.maximum(err, 1e-9) * 1e6, lw=0.8)
    ax.set(xlabel="t [s]", ylabel="|x_true - x_des| [µm]", title=f"tracking error - {label}")
    files.append(save_figure(fig, out / "tracking_error.png"))
    return files


def save_figure(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
