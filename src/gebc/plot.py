"""Fig. 1-style plots: each controller's envelope as a step curve with the certified region shaded,
and the forward-invariance cap as a red dotted line."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

COLORS = ["tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:olive"]
LINESTYLES = ["-", "--", "-.", (0, (5, 1, 1, 1))]


def plot_envelopes(result: Any, *, path: str | os.PathLike | None = None, ax: Any = None, title: str | None = None):
    """Draw ``result`` (an EnvelopeResult); save ``path``.png and .svg if given. Returns the Axes."""
    import matplotlib

    if ax is None and path is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(7, 4.5))
    curves = []
    for k, env in enumerate(result.envelopes):
        x = np.repeat(np.degrees(env.theta_edges), 2)[1:-1]
        y = np.repeat(env.values, 2)
        ax.fill_between(x, 0, y, color=COLORS[k % len(COLORS)], alpha=0.18, linewidth=0)
        curves.append((x, y))
    for k, (env, (x, y)) in enumerate(zip(result.envelopes, curves)):  # lines over all fills, distinct dashes where they coincide
        ax.plot(x, y, color=COLORS[k % len(COLORS)], linewidth=1.8, linestyle=LINESTYLES[k % len(LINESTYLES)], label=f"{env.name} ({env.output})")
    b = result.barrier
    theta_hi = result.envelopes[0].theta_edges[-1]
    t = np.linspace(theta_hi / 400, theta_hi, 400)
    cap = b["mu1"] * (b["D"] - 1 + np.cos(t)) / np.sin(t)
    top = max(float(np.nanmax([e.values.max() for e in result.envelopes])), 1e-9)
    ax.plot(np.degrees(t), cap, "r:", linewidth=1.8, label=f"forward-invariance cap (mu1 = {b['mu1']:g})")
    ax.set_ylim(0, top * 1.25)
    ax.set_xlim(0, math.degrees(theta_hi))
    ax.set_xlabel("attitude error theta (deg)")
    ax.set_ylabel("angular rate |Omega| (rad/s)")
    ax.set_title(title or f"Safe flight envelope: {result.scenario.get('name', '')}".strip(": "))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    if own:
        fig.tight_layout()
    if path is not None:
        p = Path(path)
        stem = p.with_suffix("") if p.suffix in (".png", ".svg") else p
        stem.parent.mkdir(parents=True, exist_ok=True)
        ax.figure.savefig(stem.with_suffix(".png"), dpi=150)
        ax.figure.savefig(stem.with_suffix(".svg"))
        if own:
            plt.close(ax.figure)
    return ax
