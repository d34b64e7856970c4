"""A grid of eval figures for the README: a run's forecasts of the first scenes of a
split, drawn by eval's own ``--plot-dir`` figures and tiled into one image.

    python -m experiments.figure_grid --run-dir runs/default \\
        --data data/processed/tiny/test --out experiments/results/figures_default.png \\
        [--top-mode platoon]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from experiments.harness import Arg, parser
from hgcrn_jax.checkpoints import quiet_checkpoint_logs  # noqa: E402
from hgcrn_jax.config import CHOICES  # noqa: E402
from hgcrn_jax.scoring import evaluate  # noqa: E402
from hgcrn_jax.viz import save_figure  # noqa: E402


def tile(images: list[Path], out: Path, cols: int, title: str) -> None:
    """Tile PNG files into one figure of ``cols`` columns (each tile keeps its pixels)."""
    rows = -(-len(images) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows + 0.4), dpi=100)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, path in zip(axes.ravel(), images):
        ax.imshow(plt.imread(path))
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    save_figure(fig, out)


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(
        __doc__,
        checkpoint=Arg(required=True, help="run or model folder"),
        data=Arg(required=True, help="a preprocessed or raw split"),
        out=Arg(required=True, help="the PNG to write"),
    )
    ap.add_argument("--count", type=int, default=6, help="scenes (6)")
    ap.add_argument("--cols", type=int, default=3, help="columns (3)")
    ap.add_argument(
        "--top-mode",
        choices=CHOICES["model.top_mode"],
        default=None,
        help="the ranking that marks the top mode (the folder's model.top_mode by default)",
    )
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        evaluate(
            args.checkpoint,
            args.data,
            plot_dir=Path(tmp),
            max_plots=args.count,
            log=lambda _: None,
            top_mode=args.top_mode,
        )
        images = sorted(Path(tmp).glob("*.png"))
        title = f"{args.checkpoint.name} on {args.data.name}: the first {len(images)} scenes"
        title += f" (top mode: {args.top_mode})" if args.top_mode else ""
        tile(images, args.out, args.cols, title)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
