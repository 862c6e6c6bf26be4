"""The two modern grasp networks, written from their papers' descriptions (no release code).

Both map an image crop to four maps of the crop's size: grasp quality, ``cos 2θ``,
``sin 2θ`` and the gripper opening scaled (:mod:`bnsae.modern.targets`); a grasp is read
at the quality map's local maxima (:mod:`bnsae.modern.decode`). The layer numbers are
those the papers and their public releases document (docs/modern.md).

* :class:`GRConvNet`: Kumra, Joshi and Sahin, "Antipodal Robotic Grasping using
  Generative Residual Convolutional Neural Network" (IROS 2020), the release's
  ``grconvnet3``: RGB-D input (4 channels) at 224 x 224; encoder conv 9x9/1 (32),
  conv 4x4/2 (64), conv 4x4/2 (128), each with batch norm and ReLU; five residual blocks
  at 128 channels (conv 3x3, BN, ReLU, conv 3x3, BN, plus the input); decoder transposed
  conv 4x4/2 (64) and 4x4/2 (32) with BN and ReLU, then a transposed conv 9x9/1 (32);
  dropout 0.1 before four 2x2 conv heads; Xavier-uniform initialisation.
* :class:`GGCNN`: Morrison, Corke and Leitner, "Closing the Loop for Robotic Grasping: A
  Real-time, Generative Grasp Synthesis Approach" (RSS 2018): depth only, 300 x 300 in
  the paper's Cornell experiments; convs 9x9/3 (32), 5x5/2 (16), 3x3/2 (8) and transposed
  convs 3x3/2 (8), 5x5/2 (16), 9x9/3 (32), all with ReLU, no batch norm; the same four
  2x2 heads. 62,420 parameters here (the paper: about 62k).

Padding is this project's choice, made so that every map has exactly the input's size:
the 2x2 heads read their input padded by one pixel on the right and bottom.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

METHODS = ("grconvnet", "ggcnn")
HEADS = ("quality", "cos", "sin", "width")


class _Heads(nn.Module):
    """Four 2x2 convolutions with one output each (quality, cos 2θ, sin 2θ, width), on the
    input padded by one pixel right and bottom so that the maps keep the input's size."""

    def __init__(self, channels: int, dropout: float = 0.0):
        super().__init__()
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.heads = nn.ModuleList(nn.Conv2d(channels, 1, kernel_size=2) for _ in HEADS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(self.drop(x), (0, 1, 0, 1))
        return torch.cat([h(x) for h in self.heads], dim=1)            # (B, 4, H, W)


class _Residual(nn.Module):
    """GR-ConvNet's residual block: conv 3x3, BN, ReLU, conv 3x3, BN, plus the input."""

    def __init__(self, ch: int):
        super().__init__()
        self.c1, self.b1 = nn.Conv2d(ch, ch, 3, padding=1), nn.BatchNorm2d(ch)
        self.c2, self.b2 = nn.Conv2d(ch, ch, 3, padding=1), nn.BatchNorm2d(ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.b2(self.c2(F.relu(self.b1(self.c1(x)))))


def _conv_bn_relu(conv: nn.Module, ch: int) -> nn.Sequential:
    return nn.Sequential(conv, nn.BatchNorm2d(ch), nn.ReLU(inplace=True))


class GRConvNet(nn.Module):
    """GR-ConvNet (Kumra et al., IROS 2020; module docstring): ``(B, 4, 224, 224)`` RGB-D ->
    ``(B, 4, 224, 224)`` maps (quality, cos 2θ, sin 2θ, width). Any size divisible by 4 works."""

    input_size = 224
    channels = 4

    def __init__(self, in_channels: int = 4, filters: int = 32, residual_blocks: int = 5, dropout: float = 0.1):
        super().__init__()
        f = filters
        self.encoder = nn.Sequential(
            _conv_bn_relu(nn.Conv2d(in_channels, f, 9, stride=1, padding=4), f),
            _conv_bn_relu(nn.Conv2d(f, 2 * f, 4, stride=2, padding=1), 2 * f),
            _conv_bn_relu(nn.Conv2d(2 * f, 4 * f, 4, stride=2, padding=1), 4 * f))
        self.residual = nn.Sequential(*[_Residual(4 * f) for _ in range(residual_blocks)])
        self.decoder = nn.Sequential(
            _conv_bn_relu(nn.ConvTranspose2d(4 * f, 2 * f, 4, stride=2, padding=1), 2 * f),
            _conv_bn_relu(nn.ConvTranspose2d(2 * f, f, 4, stride=2, padding=1), f),
            nn.ConvTranspose2d(f, f, 9, stride=1, padding=4))
        self.heads = _Heads(f, dropout)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight, gain=1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.heads(self.decoder(self.residual(self.encoder(x))))


class GGCNN(nn.Module):
    """GG-CNN (Morrison et al., RSS 2018; module docstring): ``(B, 1, 300, 300)`` depth ->
    ``(B, 4, 300, 300)`` maps. Any size divisible by 12 works."""

    input_size = 300
    channels = 1

    def __init__(self, in_channels: int = 1, filters=(32, 16, 8)):
        super().__init__()
        a, b, c = filters
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, a, 9, stride=3, padding=3), nn.ReLU(inplace=True),
            nn.Conv2d(a, b, 5, stride=2, padding=2), nn.ReLU(inplace=True),
            nn.Conv2d(b, c, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(c, c, 3, stride=2, padding=1, output_padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(c, b, 5, stride=2, padding=2, output_padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(b, a, 9, stride=3, padding=3), nn.ReLU(inplace=True))
        self.heads = _Heads(a)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight, gain=1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.heads(self.net(x))


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown modern method {method!r}; choose from {METHODS}")
    return method


def build_net(method: str) -> nn.Module:
    """A freshly initialised network of ``method`` (``"grconvnet"`` or ``"ggcnn"``), on the CPU
    (the caller moves it to its device; seed torch first for a deterministic initialisation)."""
    return {"grconvnet": GRConvNet, "ggcnn": GGCNN}[check_method(method)]()


def map_loss(method: str, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Each paper's loss, summed over the four maps: GR-ConvNet smooth L1 (Kumra et al.,
    Sec. IV), GG-CNN mean squared error (Morrison et al., Sec. IV-B). ``pred`` and
    ``target`` ``(B, 4, H, W)``; each map's loss is its mean over pixels and batch."""
    fn = {"grconvnet": F.smooth_l1_loss, "ggcnn": F.mse_loss}[check_method(method)]
    return sum(fn(pred[:, k], target[:, k]) for k in range(len(HEADS)))
