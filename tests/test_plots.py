"""plots: figures without pyplot, so a notebook's inline backend survives train()."""

import subprocess
import sys

import numpy as np

from rlfoundations.plots import learning_curve, moving_average


def test_importing_plots_leaves_the_backend_and_pyplot_alone():
    code = ("import sys, matplotlib, rlfoundations.plots, rlfoundations.experiments.variance;"
            "print(matplotlib.get_backend(), 'matplotlib.pyplot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"MPLBACKEND": "svg", "PATH": ""}).stdout.split()
    assert out == ["svg", "False"]


def test_learning_curve_writes_a_png(tmp_path):
    path = learning_curve(np.arange(30.0), tmp_path / "c.png", window=5, target=20.0)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_moving_average_is_the_trailing_mean():
    np.testing.assert_allclose(moving_average([1, 2, 3, 4], window=2), [1, 1.5, 2.5, 3.5])
