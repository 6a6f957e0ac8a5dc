"""PNG figures of a recorded run: the path, the drive torques (paper Fig. 8), the S-channels with and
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


def productive_s_channels(arrays: dict[str, np.ndarray], mechanism: Mechanism) -> np.ndarray:
    """The productive part (eq. 11) of the recorded S-channels at the recorded `x_est` (for the PSD laws
    the measured tool point: where the law itself projected)."""
    out = np.zeros_like(arrays["s_channel"])
    for k, (x, s) in enumerate(zip(arrays["x_est"], arrays["s_channel"], strict=True)):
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

    limit = _torque_limit(meta)
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for i, a in enumerate(axes):
        a.plot(t, arrays["torque_cmd"][run, i], lw=0.8, color=f"C{i}", label=f"drive {i + 1}")
        if limit is not None:
            a.axhline(limit, color="0.35", ls="--", lw=0.8, label=f"torque limit ±{limit:g} N·m")
            a.axhline(-limit, color="0.35", ls="--", lw=0.8)
        a.set_ylabel(f"u{i + 1} [N·m]")
    axes[-1].set_xlabel("t [s]")
    _figure_legend(fig, axes)
    fig.suptitle(f"drive torques (arm side) - {label} - {_geometry(meta)}")
    files.append(save_figure(fig, out / "torques.png"))

    prod = productive_s_channels({k: v[run] for k, v in arrays.items()}, mechanism)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i in range(4):
        axes[0].plot(t, arrays["s_channel"][run, i], lw=0.8, color=f"C{i}", label=f"drive {i + 1}")
        axes[1].plot(t, prod[:, i], lw=0.8, color=f"C{i}")
    axes[0].plot(t, arrays["s_unproductive"][run], "k", lw=1.2, label="unproductive norm")
    axes[0].set(ylabel="S-channel [N·m]", title="S-channels (integrator states)")
    axes[1].set(ylabel="[N·m]", xlabel="t [s]", title="their productive part (eq. 11 projection)")
    _figure_legend(fig, axes)
    fig.suptitle(f"I/S-channels of this run - {label} - {_geometry(meta)}")
    files.append(save_figure(fig, out / "s_channels.png"))

    err = np.linalg.norm(arrays["x_true"][run] - arrays["x_des"][run], axis=1)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.semilogy(t, np.maximum(err, 1e-9) * 1e6, lw=0.8)
    ax.set(xlabel="t [s]", ylabel="|x_true - x_des| [µm]", title=f"tracking error - {label}")
    files.append(save_figure(fig, out / "tracking_error.png"))
    return files


def _torque_limit(meta: dict[str, Any]) -> float | None:
    """The drives' torque limit at the arm (N·m) from a recording's robot, if it has one."""
    try:
        d = meta["robot"]["drive"]
        return float(d["torque_limit"]) * float(d["gear_ratio"])
    except (KeyError, TypeError, ValueError):
        return None


def _geometry(meta: dict[str, Any]) -> str:
    """Which robot a recording ran on: the ideal geometry or its inaccuracy."""
    inac = (meta.get("robot") or {}).get("inaccuracy") or {}
    mode = inac.get("mode")
    if mode == "ideal" or (mode == "random" and not inac.get("tolerance")):
        return "ideal geometry"
    if mode == "random":
        return f"±{float(inac['tolerance']) * 1e3:g} mm inaccurate geometry (seed {inac.get('seed')})"
    return "explicit geometric deviations" if mode == "explicit" else "geometry unknown"


def _figure_legend(fig: plt.Figure, axes: Any) -> None:
    """One legend for every panel of a figure: each labelled line once, under the title."""
    seen: dict[str, Any] = {}
    for ax in np.ravel(axes):
        for handle, name in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(name, handle)
    fig.legend(list(seen.values()), list(seen), loc="lower center", fontsize=7, ncol=min(len(seen), 6))


def save_figure(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout(rect=(0, 0.05, 1, 1) if fig.legends else None)  # room for a figure legend
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
