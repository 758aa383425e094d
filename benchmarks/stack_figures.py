"""Stack PNG pictures (e.g. the `error.png` of several `fast.reconstruct` runs), each under a caption.

    python benchmarks/stack_figures.py OUT.png "TITLE" RUN1/error.png "caption 1" RUN2/error.png "caption 2" ...

`benchmarks/results/reconstruction_accuracy_arm-bend_errors.png` is made this way from the runs that
`benchmarks/reconstruction_accuracy.py` leaves under its `--work` folder.
"""
from __future__ import annotations

import sys
from pathlib import Path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 4 or len(argv) % 2:
        raise SystemExit("usage: stack_figures.py OUT.png TITLE PICTURE CAPTION [PICTURE CAPTION ...]")
    out, title, rest = Path(argv[0]), argv[1], argv[2:]
    items = list(zip(rest[0::2], rest[1::2]))
    for path, _ in items:
        if not Path(path).is_file():
            raise SystemExit(f"stack_figures.py: no picture at {path}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    images = [mpimg.imread(path) for path, _ in items]
    width = max(im.shape[1] for im in images) / 100
    height = sum(im.shape[0] for im in images) / 100 * 1.12 + 0.4
    fig, axes = plt.subplots(len(images), 1, figsize=(width, height), dpi=100, squeeze=False)
    for ax, image, (_, caption) in zip(axes[:, 0], images, items):
        ax.imshow(image)
        ax.set_title(caption, fontsize=10)
        ax.axis("off")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
