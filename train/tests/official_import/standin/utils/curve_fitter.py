"""Stand-in ``BSplineFitter``: only its clamped uniform knot vector ``t`` on [0, T - 1]."""

import numpy as np


class BSplineFitter:
    def __init__(self, T, k=3, n_ctrl=8):
        inner = np.linspace(0.0, T - 1.0, n_ctrl - k + 1)
        self.t = np.concatenate([np.zeros(k), inner, np.full(k, T - 1.0)])
        self.T, self.k, self.n_ctrl = T, k, n_ctrl
