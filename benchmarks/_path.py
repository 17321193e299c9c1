"""Import first in a benchmark that runs MuJoCo: moves this folder to the end of sys.path
and quiets MuJoCo's warning about Gymnasium's own HalfCheetah model (``quiet_asset_warnings``).

Python puts a script's folder first on sys.path, and this folder holds ``mujoco.py`` (the
name the benchmark has always had), which would then shadow the ``mujoco`` package that
Gymnasium imports. At the end of the path the folder's helpers (``_common``) still import,
and ``import mujoco`` finds the package.
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE] + [str(HERE)]

try:  # MuJoCo 4.2's warning about Gymnasium's HalfCheetah model, dropped as our envs drop it
    from rlfoundations.envs import quiet_asset_warnings  # (Stable-Baselines3's envs too)

    quiet_asset_warnings()
except ImportError:  # no MuJoCo, or SBX's own environment (without this package)
    pass
