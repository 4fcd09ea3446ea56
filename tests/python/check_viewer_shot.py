"""Measures a screenshot of the Rerun viewer: how much of the viewport holds drawn data.

Usage: check_viewer_shot.py SHOT.png -> prints JSON {"coloured": fraction, "drawn": fraction}.
"coloured" is the share of the viewport's pixels (right of the blueprint panel, above the
time panel, left of the notification toasts) that are saturated colours: plot lines, points
and the 3D scene, never the viewer's grey chrome or an empty grid. "drawn" is the share
unlike the viewport's background: an empty viewport (no view at all) is one flat colour.
"""

import json
import sys

import numpy as np
from PIL import Image


def main(path: str) -> None:
    img = np.asarray(Image.open(path).convert("RGB")).astype(np.float64) / 255.0
    h, w, _ = img.shape
    # The default layout: blueprint panel on the left ~14 %, time panel below ~72 %, the
    # notification toasts on the right from ~76 %.
    view = img[int(0.04 * h) : int(0.72 * h), int(0.15 * w) : int(0.76 * w)]
    mx = view.max(axis=2)
    mn = view.min(axis=2)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0.0)
    coloured = float(((sat > 0.45) & (mx > 0.35)).mean())
    # Anything unlike the viewport's background colour: views, their titles, axes, data.
    flat = (view * 255).astype(np.uint8).reshape(-1, 3)
    colours, counts = np.unique(flat, axis=0, return_counts=True)
    background = colours[counts.argmax()].astype(np.float64) / 255.0
    drawn = float((np.abs(view - background).max(axis=2) > 0.08).mean())
    print(json.dumps({"coloured": coloured, "drawn": drawn, "width": w, "height": h}))


if __name__ == "__main__":
    main(sys.argv[1])
