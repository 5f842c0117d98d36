"""Loading the kernels sets numba's CPU target up without importing all of scipy.linalg (`kernels`'s first lines),
and leaves scipy.linalg, and numba's own linear algebra, working as usual afterwards."""

from __future__ import annotations

import subprocess
import sys

SCRIPT = r"""
import importlib.util
import sys

made = []  # every module the kernels' set-up makes by itself: scipy's BLAS for Cython
module_from_spec = importlib.util.module_from_spec
importlib.util.module_from_spec = lambda spec: made.append(module_from_spec(spec)) or made[-1]
from services.environment import kernels
importlib.util.module_from_spec = module_from_spec
print("made", [mod.__name__ for mod in made])
print("linalg-before", "scipy.linalg" in sys.modules, "scipy.linalg.cython_blas" in sys.modules)

import numba
import numpy as np
import scipy.linalg

@numba.njit
def dot_and_solve(a, b):
    return np.dot(a, b), np.linalg.solve(a, b)

d, x = dot_and_solve(np.array([[2.0, 1.0], [1.0, 3.0]]), np.array([1.0, 2.0]))
print("numba", d.tolist(), [round(float(v), 12) for v in x])
print("scipy", [round(float(v), 12) for v in scipy.linalg.solve([[2.0, 1.0], [1.0, 3.0]], [1.0, 2.0])],
      "dgemm" in scipy.linalg.cython_blas.__pyx_capi__)
print("same", sys.modules["scipy.linalg.cython_blas"] is made[0])
"""


def test_numba_is_set_up_without_scipy_linalg_and_both_work_after():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300, check=True)
    lines = r.stdout.split("\n")
    assert lines.pop(0) == "made ['scipy.linalg.cython_blas']"
    assert lines[0] == "linalg-before False False"
    # [[2, 1], [1, 3]] @ [1, 2] = [4, 7]; its solution: 2x + y = 1, x + 3y = 2 -> x = 1/5, y = 3/5
    assert lines[1] == "numba [4.0, 7.0] [0.2, 0.6]"
    assert lines[2] == "scipy [0.2, 0.6] True"
    assert lines[3] == "same True"  # scipy.linalg uses the module the set-up loaded: the extension is loaded once
