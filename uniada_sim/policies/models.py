"""End-to-end driving policies: (frames, speed) -> normalised (acceleration, steering).

Inputs: ``frames`` float (B, H, W, 3) RGB in pixel levels [0, 255] — exactly what
the camera delivers, so a pixel-space perturbation reaches the network as it
would on the road — and ``speed`` (B,) in m/s. Normalisation happens inside.
Output: (B, 2) in [-1, 1] (tanh), index 0 acceleration, 1 steering.

No layer uses batch statistics in eval mode, so in ``model.eval()`` a frame's
output never depends on the other frames of its batch (the attacks' per-image
gradients rely on this).
"""
from __future__ import annotations

import torch
from torch import nn

SPEED_SCALE = 30.0  # [m/s] speed input divided by this
SPEED_EMBED_SCALE = 10.0  # [m/s] speed divided by this before PilotNet's speed encoder (speed_features > 0)


class PilotNet(nn.Module):
    """DAVE-2 / PilotNet (Bojarski et al. 2016): five convolutions, four dense layers, speed input.

    ``speed_features`` = 0 (the original layout): the speed is one more input of the first dense
    layer, behind the same dropout as the image features, so training zeroes it in a fifth of the
    samples and the policy learns to predict acceleration from the picture alone; its speed then
    drifts (it crawls, or stops in a curve). ``speed_features`` = k > 0: a two-layer encoder maps the
    speed to k features that join the image features after the dropout.
    """

    def __init__(self, height: int = 64, width: int = 128, dropout: float = 0.2, speed_features: int = 0):
        super().__init__()
        if speed_features < 0:
            raise ValueError(f"PilotNet speed_features = {speed_features}: expected 0 (speed as one input) "
                             "or a number of features > 0")
        self.frame_hw = (height, width)
        self.features = nn.Sequential(
            nn.Conv2d(3, 24, 5, stride=2), nn.ELU(),
            nn.Conv2d(24, 36, 5, stride=2), nn.ELU(),
            nn.Conv2d(36, 48, 5, stride=2), nn.ELU(),
            nn.Conv2d(48, 64, 3), nn.ELU(),
            nn.Conv2d(64, 64, 3), nn.ELU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n = self.features(torch.zeros(1, 3, height, width)).shape[1]
        self.speed_encoder = None
        if speed_features:
            self.speed_encoder = nn.Sequential(nn.Linear(1, speed_features), nn.ELU(),
                                               nn.Linear(speed_features, speed_features), nn.ELU())
        self.head = nn.Sequential(
            nn.Dropout(dropout), nn.Linear(n + max(speed_features, 1), 100), nn.ELU(),
            nn.Linear(100, 50), nn.ELU(), nn.Linear(50, 10), nn.ELU(), nn.Linear(10, 2), nn.Tanh(),
        )

    def forward(self, frames: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        x = frames.permute(0, 3, 1, 2) / 127.5 - 1.0
        f = self.features(x)
        if self.speed_encoder is None:
            return self.head(torch.cat([f, (speed.reshape(-1, 1) / SPEED_SCALE)], dim=1))
        v = self.speed_encoder(speed.reshape(-1, 1) / SPEED_EMBED_SCALE)
        return self.head[1:](torch.cat([self.head[0](f), v], dim=1))


class BasicBlock(nn.Module):
    """ResNet basic block (He et al. 2016): two 3x3 convolutions with a residual connection."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + idt)


class ResNet(nn.Module):
    """ResNet of basic blocks in the ImageNet layout, with torchvision's parameter names (``conv1``,
    ``bn1``, ``layer1``..``layer4``, ``fc``), so third-party checkpoints load strictly.

    ResNet18: ``layers=(2, 2, 2, 2)``; ResNet34: ``(3, 4, 6, 3)``. ``pool`` replaces the global average
    pool (coiltraine pools 2x2 on 88x200 inputs, giving ``fc_in = 1536`` features).
    """

    def __init__(self, layers=(2, 2, 2, 2), num_classes: int = 1000, pool: nn.Module | None = None,
                 fc_in: int = 512):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin, stages = 64, []
        for i, (w, n) in enumerate(zip((64, 128, 256, 512), layers)):
            blocks = []
            for j in range(n):
                blocks.append(BasicBlock(cin, w, 2 if (j == 0 and i > 0) else 1))
                cin = w
            stages.append(nn.Sequential(*blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.avgpool = pool if pool is not None else nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(fc_in, num_classes)

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(self.avgpool(x).flatten(1))


class CILRS(nn.Module):
    """CILRS-style (Codevilla et al. 2019): ResNet perception, speed measurement input,
    action head and a speed-prediction head (the regulariser against inertia).

    BatchNorm uses running statistics in eval mode, so outputs are batch-independent there.
    """

    def __init__(self, height: int = 64, width: int = 128, widths=(32, 64, 128, 256), blocks=(1, 1, 1, 1)):
        super().__init__()
        self.frame_hw = (height, width)
        self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 5, 2, 2, bias=False), nn.BatchNorm2d(widths[0]),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        layers, cin = [], widths[0]
        for i, (w, n) in enumerate(zip(widths, blocks)):
            for j in range(n):
                layers.append(BasicBlock(cin, w, stride=2 if (j == 0 and i > 0) else 1))
                cin = w
        self.perception = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.measurements = nn.Sequential(nn.Linear(1, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU())
        self.join = nn.Sequential(nn.Linear(cin + 64, 256), nn.ReLU())
        self.branch = nn.Sequential(nn.Linear(256, 128), nn.ReLU(), nn.Dropout(0.2), nn.Linear(128, 2), nn.Tanh())
        self.speed_branch = nn.Sequential(nn.Linear(cin, 128), nn.ReLU(), nn.Linear(128, 1))

    def forward_all(self, frames: torch.Tensor, speed: torch.Tensor):
        """(actions (B, 2), predicted speed (B,) [m/s])."""
        x = frames.permute(0, 3, 1, 2) / 127.5 - 1.0
        f = self.perception(self.stem(x))
        m = self.measurements(speed.reshape(-1, 1) / SPEED_SCALE)
        act = self.branch(self.join(torch.cat([f, m], dim=1)))
        return act, self.speed_branch(f).squeeze(1) * SPEED_SCALE

    def forward(self, frames: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        return self.forward_all(frames, speed)[0]


def state_dict_mismatch(model: nn.Module, state: dict) -> str | None:
    """Why ``state`` cannot load strictly into ``model`` (keys, then shapes), or None if it can."""
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        return f"missing keys {missing[:5]}, unexpected keys {unexpected[:5]}"
    for k, v in expected.items():
        if state[k].shape != v.shape:
            return f"tensor {k!r} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
    return None


ARCHS: dict[str, type[nn.Module]] = {"pilotnet": PilotNet, "cilrs": CILRS}


def build_model(arch: str, **kwargs) -> nn.Module:
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {sorted(ARCHS)}")
    return ARCHS[arch](**kwargs)
