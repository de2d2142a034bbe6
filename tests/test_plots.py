"""Pictures that no CLI command draws (the benchmarks' figures)."""

import numpy as np
from PIL import Image

from evoslam.io.mapfile import MapImage
from evoslam.plots import plot_paths_and_profiles


def test_paths_and_profiles_figure_is_a_png_of_both_panels(tmp_path):
    img = MapImage(np.full((40, 60), 254, dtype=np.uint8), 0.1, np.array([0.0, 0.0]))
    t = np.linspace(0, 2 * np.pi, 50)
    truth = np.c_[3 + np.cos(t), 2 + np.sin(t), t]
    out = tmp_path / "f.png"
    plot_paths_and_profiles(
        out,
        img,
        truth,
        {"a": truth + 0.05, "b": truth - 0.05},
        np.arange(0, 50, 5),
        {"a": np.ones(10), "b": np.arange(10.0)},
        "error",
        "title",
    )
    with Image.open(out) as im:
        w, h = im.size
    assert w > 1.5 * h  # two panels side by side
    assert not list(tmp_path.glob(".*tmp*"))  # written through a temporary file
