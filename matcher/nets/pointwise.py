"""The 1x1-conv head ``conv 1x1 (Cin -> hidden), ReLU, conv 1x1 (hidden -> Cout)``, cache-blocked.

Both the Base network (7 -> 256 -> C at 25x25) and the ResNet heads (128/2048 -> 256 -> C) end in
this pattern. Run as two convolutions, the 256-channel hidden map is the largest tensor of the
whole Base network (B x 256 x 25 x 25 float32: 164 MB at B = 256) and training is bound by
memory traffic on it: written by the first conv, read and written by the ReLU, kept for backward,
read again by both backward convolutions.

``PointwiseMLP`` computes the same function row by row over the cells (a cell = one pixel of
the feature map) in chunks of ``CHUNK_ROWS`` rows, so the hidden activations of a chunk
(``CHUNK_ROWS x 256 x 4`` bytes = 1 MiB) stay in cache and are never stored: backward recomputes
them per chunk (activation recomputation, as in gradient checkpointing). Measured on 2 CPU cores
(B = 256, 25x25 cells, forward + backward): 680 ms as two convs, 199 ms fused.

Exactly the same parameters (``fc1``, ``fc2`` are ordinary ``nn.Conv2d`` 1x1 layers) and the
same function: the fused path is used on CPU in float32 when autocast is off; on CUDA or under
autocast the two convolutions run as usual (cuDNN / bf16 kernels are the better choice there).
The only difference to the unfused layers is floating-point summation order, plus the ReLU
subgradient at hidden values within rounding of 0.
"""

from __future__ import annotations

import torch
from torch import nn

CHUNK_ROWS = 1024  # rows (cells) per block: 1 MiB of float32 hidden activations at 256 wide


class _FusedMLP(torch.autograd.Function):
    """y = relu(x W1^T + b1) W2^T + b2 over rows ``x (M, Cin)``; the hidden is recomputed."""

    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2):
        out = x.new_empty(x.shape[0], w2.shape[0])
        for s in range(0, x.shape[0], CHUNK_ROWS):
            h = torch.addmm(b1, x[s:s + CHUNK_ROWS], w1.T).clamp_min_(0)
            torch.addmm(b2, h, w2.T, out=out[s:s + CHUNK_ROWS])
        ctx.save_for_backward(x, w1, b1, w2)
        return out

    @staticmethod
    def backward(ctx, gy):
        x, w1, b1, w2 = ctx.saved_tensors
        gy = gy.contiguous()
        gx = torch.empty_like(x)
        gw1, gb1, gw2 = torch.zeros_like(w1), torch.zeros_like(b1), torch.zeros_like(w2)
        for s in range(0, x.shape[0], CHUNK_ROWS):
            xs, g = x[s:s + CHUNK_ROWS], gy[s:s + CHUNK_ROWS]
            h = torch.addmm(b1, xs, w1.T)
            active = h > 0
            h.clamp_min_(0)
            gw2.addmm_(g.T, h)
            gh = (g @ w2).mul_(active)
            gw1.addmm_(gh.T, xs)
            gb1 += gh.sum(0)
            torch.mm(gh, w1, out=gx[s:s + CHUNK_ROWS])
        return gx, gw1, gb1, gw2, gy.sum(0)


class PointwiseMLP(nn.Module):
    """``(B, Cin, H, W) -> (B, Cout, H, W)``: 1x1 conv, ReLU, 1x1 conv (see module doc)."""

    def __init__(self, in_ch: int, hidden: int, out_ch: int, fused: bool = True):
        super().__init__()
        self.fc1 = nn.Conv2d(in_ch, hidden, 1)
        self.fc2 = nn.Conv2d(hidden, out_ch, 1)
        self.fused = fused

    def use_fused(self, x: torch.Tensor) -> bool:
        return (self.fused and x.device.type == "cpu" and x.dtype == torch.float32
                and self.fc1.weight.dtype == torch.float32
                and not torch.is_autocast_enabled("cpu"))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.use_fused(x):
            return self.fc2(torch.relu(self.fc1(x)))
        b, c, h, w = x.shape
        rows = x.permute(0, 2, 3, 1).reshape(-1, c)
        y = _FusedMLP.apply(rows, self.fc1.weight.flatten(1), self.fc1.bias,
                            self.fc2.weight.flatten(1), self.fc2.bias)
        # Channels-last view of the output; callers that need NCHW-contiguous call .contiguous().
        return y.view(b, h, w, -1).permute(0, 3, 1, 2)
