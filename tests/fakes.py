"""Small stand-ins shared by several test modules."""

import torch


class ScriptedPredictor(torch.nn.Module):
    """A keypose predictor that returns the next of a fixed list of (normalized) keyposes at each call."""

    def __init__(self, targets):
        super().__init__()
        self.targets, self.calls = targets, 0

    def forward(self, obs, last):
        t = self.targets[min(self.calls, len(self.targets) - 1)]
        self.calls += 1
        return torch.as_tensor(t, dtype=torch.float32).unsqueeze(0)
