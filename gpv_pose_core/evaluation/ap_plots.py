"""PNG plots of NOCS average precision against the IoU, rotation and translation thresholds.

Uses matplotlib's Agg canvas directly (no pyplot, no global backend switch), so it works headless
and in threads. The curves are those the reference evaluation draws: AP vs 3D IoU threshold; AP
vs rotation threshold with no translation limit (100 cm); AP vs translation threshold with no
rotation limit (360 degrees); one line per category with ground truth, plus the mean.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gpv_pose_core.categories import CATEGORIES
from gpv_pose_core.evaluation.nocs_metrics import NocsEvaluation

__all__ = ["PLOT_FILES", "save_ap_plots"]

PLOT_FILES: tuple[str, ...] = ("ap_vs_iou.png", "ap_vs_rotation.png", "ap_vs_translation.png")


def _plot(
    path: Path, x: np.ndarray, curves: dict[str, np.ndarray], xlabel: str, title: str
) -> None:
    figure = Figure(figsize=(6.4, 4.8), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(1, 1, 1)
    for name, y in curves.items():
        style = {"color": "black", "linewidth": 2.5} if name == "mean" else {"linewidth": 1.2}
        axes.plot(x, 100.0 * y, label=name, **style)
    axes.set_xlabel(xlabel)
    axes.set_ylabel("AP (%)")
    axes.set_ylim(0.0, 100.0)
    axes.set_xlim(float(x[0]), float(x[-1]))
    axes.set_title(title)
    axes.grid(True, alpha=0.3)
    axes.legend(loc="best", fontsize="small")
    figure.tight_layout()
    figure.savefig(path, format="png")


def save_ap_plots(evaluation: NocsEvaluation, out_dir: str | Path) -> list[Path]:
    """Write the three AP plots of ``evaluation`` into ``out_dir`` (created if needed).

    Returns:
        the written paths, in the order of :data:`PLOT_FILES`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [(c.name, c.index) for c in CATEGORIES if evaluation.num_gt[c.index] > 0]
    rows.append(("mean", -1))
    iou_label = "corrected 3D IoU" if evaluation.corrected_iou else "3D IoU (NOCS reference)"
    paths = [out / name for name in PLOT_FILES]
    _plot(
        paths[0],
        evaluation.iou_thresholds,
        {name: evaluation.iou_aps[row] for name, row in rows},
        f"{iou_label} threshold",
        "AP vs 3D IoU",
    )
    # The last degree / shift threshold is the appended "no limit" one: not on the x axis.
    _plot(
        paths[1],
        evaluation.degree_thresholds[:-1],
        {name: evaluation.pose_aps[row, :-1, -1] for name, row in rows},
        "rotation error threshold (degrees)",
        "AP vs rotation (no translation limit)",
    )
    _plot(
        paths[2],
        evaluation.shift_thresholds_cm[:-1],
        {name: evaluation.pose_aps[row, -1, :-1] for name, row in rows},
        "translation error threshold (cm)",
        "AP vs translation (no rotation limit)",
    )
    return paths
