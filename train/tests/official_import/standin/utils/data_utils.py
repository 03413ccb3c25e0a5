"""Stand-in ``StateActionNorm``: min-max to [0, 1] or [-1, 1]."""

import torch


class StateActionNorm:
    def __init__(self, min_val, max_val, device=None, dtype=torch.float32, eps=1e-8, target_range="0_1"):
        self.low = torch.as_tensor(min_val, dtype=dtype, device=device)
        self.high = torch.as_tensor(max_val, dtype=dtype, device=device)
        self.eps = eps
        self.signed = target_range == "-1_1"

    def normalize(self, x):
        unit = (x.to(self.low.dtype) - self.low) / (self.high - self.low + self.eps)
        return unit * 2 - 1 if self.signed else unit

    def denormalize(self, y):
        unit = (y.to(self.low.dtype) + 1) / 2 if self.signed else y.to(self.low.dtype)
        return unit * (self.high - self.low) + self.low
