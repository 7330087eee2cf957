"""The report's figures (matplotlib, no display): grasp success per method, depth errors per
method, the NeRF's loss curve."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_bars(path: Path, methods: list[str], lifted: list[int], trials: list[int]) -> None:
    """Lifted / trials per method as bars (a method with no trial shows as 0 with 'no grasp')."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(1.4 * len(methods) + 2, 3.2), dpi=120)
    rates = [100.0 * n / t if t else 0.0 for n, t in zip(lifted, trials)]
    bars = ax.bar(methods, rates, color=["#2a9d8f" if t else "#bbbbbb" for t in trials])
    for bar, n, t in zip(bars, lifted, trials):
        ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height() + 2, f"{n}/{t}" if t else "no grasp",
                ha="center", va="bottom", fontsize=9)
    ax.set_ylim(0, 115)
    ax.set_ylabel("grasps lifted (%)")
    ax.set_title("YuMi grasp trials per depth method")
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def depth_error_bars(path: Path, methods: list[str], missing: list[float], false_surfaces: list[float],
                     median_mm: list[float | None]) -> None:
    """On the glass's pixels: missing (hole or see-through) and false-surface fractions, and the
    median error, per method."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2), dpi=120)
    x = np.arange(len(methods))
    a.bar(x - 0.2, [100 * v for v in missing], 0.4, label="missing (hole or sees through)", color="#e76f51")
    a.bar(x + 0.2, [100 * v for v in false_surfaces], 0.4, label="false surface (> 1 cm in front)", color="#f4a261")
    a.set_xticks(x, methods)
    a.set_ylabel("% of glass pixels")
    a.legend(fontsize=8, frameon=False)
    b.bar(x, [v if v is not None else 0 for v in median_mm], color="#264653")
    b.set_xticks(x, methods)
    b.set_ylabel("median |error| on glass (mm)")
    for ax in (a, b):
        ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def loss_curve(path: Path, curve: list[list[float]]) -> None:
    """Training loss (and the PSNR it implies) against the step."""
    plt = _pyplot()
    steps, loss = np.asarray(curve, dtype=float).T
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=120)
    ax.semilogy(steps, loss, color="#264653", lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (MSE)")
    right = ax.secondary_yaxis("right", functions=(lambda v: -10 * np.log10(np.maximum(v, 1e-12)),
                                                   lambda p: 10 ** (-p / 10)))
    right.set_ylabel("PSNR (dB)")
    ax.spines[["top"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def sweep_lines(path: Path, x_name: str, series: dict[str, list[tuple[float, float]]], y_label: str) -> None:
    """One line per series of (x, y) points against a swept parameter (y in [0, 1], shown in %)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.4), dpi=120)
    for name, points in series.items():
        xs, ys = zip(*sorted(points))
        ax.plot(xs, [100 * y for y in ys], marker="o", lw=1.5, label=name)
    ax.set_xlabel(x_name)
    ax.set_ylabel(y_label)
    ax.set_ylim(-5, 105)
    if len(series) > 1:
        ax.legend(fontsize=8, frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
