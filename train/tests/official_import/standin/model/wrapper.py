"""Stand-in ``DinoV2EncoderWrapper``: the backbone's patch tokens (or their mean) projected to ``out_dim``."""

from torch import nn


class DinoV2EncoderWrapper(nn.Module):
    def __init__(self, dino, pooled=False, out_dim=512):
        super().__init__()
        self.model = dino
        self.pooled = pooled
        self.linear = nn.Linear(dino.config.hidden_size, out_dim)

    def forward(self, x):
        tokens = self.model(x).last_hidden_state[:, 1:]
        if self.pooled:
            tokens = tokens.mean(dim=1, keepdim=True)
        return self.linear(tokens)
